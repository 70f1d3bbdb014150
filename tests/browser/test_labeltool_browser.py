"""LabelTool in a real JupyterLab + Chromium: thumbnails load, clicks and keys select and tag, every change is
on disk at once, undo works, a second tool on the same project follows, the explorer's selection filters."""

from __future__ import annotations

import pytest
from harness import real_errors
from sample_data import make_project

from ptl_core.user_labels import edit_user_labels, read_user_labels

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ROOT = ".ptl-labeltool[data-rendered='1']"


def on_disk(project) -> dict[int, tuple[str, str]]:
    t = read_user_labels(project)
    return {int(r.image_id): (r.tags, r.note) for r in t.itertuples()}


def wait_disk(page, project, check, timeout_ms: int = 15_000):
    """Poll the label file (read by this process, not the kernel) until ``check(labels)`` holds."""
    waited = 0
    while True:
        labels = on_disk(project)
        if check(labels):
            return labels
        if waited > timeout_ms:
            raise AssertionError(f"user_labels.parquet never reached the expected state: {labels}")
        page.wait_for_timeout(100)
        waited += 100


def test_labeltool_tags_notes_undo_and_links(lab, tmp_path):
    project = make_project(tmp_path / "p", n=24)
    ids = project.read("catalog").sort_values(["time", "image_id"])["image_id"].tolist()
    nb = lab.show([
        "from ptl_widgets import LabelTool, SampleExplorer",
        f"root = {str(project.root)!r}\ntool = LabelTool(root, height=300)\ntool",
        "tool2 = LabelTool(root, group='session')\ntool2",
    ], wait_for=ROOT, timeout_s=60)
    page = nb.page
    first = page.locator(".ptl-labeltool").nth(0)
    second = page.locator(".ptl-labeltool").nth(1)
    assert first.get_attribute("data-total") == "24"
    assert second.get_attribute("data-total") == "6"  # 24 images, 4 per session
    # virtualised: only the rows in view (and two around) are in the page, each with its thumbnail
    in_dom = int(first.get_attribute("data-tiles"))
    assert 0 < in_dom < 24
    page.wait_for_function(
        f"() => document.querySelectorAll('.ptl-labeltool')[0].querySelectorAll('img[data-loaded]').length == {in_dom}",
        timeout=30_000)
    # scrolling to the end brings the last tiles in (and their thumbnails), the first ones out
    first.locator(".ptl-scroller").evaluate("el => { el.scrollTop = el.scrollHeight; }")
    first.locator(f".ptl-tile[data-id='{ids[-1]}'] img[data-loaded]").wait_for(timeout=20_000)
    assert first.locator(f".ptl-tile[data-id='{ids[0]}']").count() == 0
    first.locator(".ptl-scroller").evaluate("el => { el.scrollTop = 0; }")
    first.locator(f".ptl-tile[data-id='{ids[0]}']").wait_for(timeout=10_000)

    # click, shift-click: three tiles; the kernel sees exactly them
    tiles = first.locator(".ptl-tile")
    tiles.nth(0).click()
    tiles.nth(2).click(modifiers=["Shift"])
    assert nb.wait_for("len(tool.selected_ids) == 3 and tool.selected_ids.tolist()") == ids[:3]

    # type a tag and click "add tag": on disk at once
    first.locator(".ptl-tag-input").fill("Snow")
    first.locator(".ptl-add").click()
    wait_disk(page, project, lambda d: sorted(d) == ids[:3] and all(v[0] == "snow" for v in d.values()))
    page.wait_for_selector(".ptl-labeltool >> .ptl-tile.ptl-selected >> text=snow", timeout=10_000)

    # keyboard: right arrow moves to the 4th tile and selects it, "1" toggles quick tag 1 (snow) on it
    first.locator(".ptl-scroller").press("ArrowRight")
    assert nb.wait_for("len(tool.selected_ids) == 1 and tool.selected_ids.tolist()") == [ids[3]]
    first.locator(".ptl-scroller").press("1")
    wait_disk(page, project, lambda d: sorted(d) == ids[:4])

    # a note, then undo it with ctrl+z
    first.locator(".ptl-note").fill("foggy morning")
    first.locator(".ptl-save-note").click()
    wait_disk(page, project, lambda d: d.get(ids[3]) == ("snow", "foggy morning"))
    first.locator(".ptl-scroller").press("Control+z")
    wait_disk(page, project, lambda d: d.get(ids[3]) == ("snow", ""))

    # the second tool (sessions) follows: all 4 images of session 0 are tagged, none of session 1
    assert nb.eval("tool2.tags['vocab']") == ["snow"]
    chip = second.locator(".ptl-tile[data-key='s0'] .ptl-tag")
    chip.wait_for(timeout=10_000)
    assert chip.inner_text() == "snow"
    assert second.locator(".ptl-tile[data-key='s1'] .ptl-tag").count() == 0

    # tagging a whole session from the second tool tags its four images
    second.locator(".ptl-tile[data-key='s1']").click()
    second.locator(".ptl-tag-input").fill("night")
    second.locator(".ptl-tag-input").press("Enter")
    wait_disk(page, project, lambda d: all("night" in d.get(i, ("", ""))[0] for i in ids[4:8]))

    # Python sets the grid selection; the explorer's selection filters the grid
    nb.execute(f"tool.selected_ids = {ids[5:9]}")
    page.wait_for_selector(".ptl-labeltool[data-selected='4']", timeout=10_000)
    nb.execute(f"ex = SampleExplorer(root)\ntool.link(ex)\nex.select({ids[10:15]})")
    page.wait_for_selector(".ptl-labeltool[data-total='5']", timeout=10_000)
    nb.execute("ex.clear()")
    page.wait_for_selector(".ptl-labeltool[data-total='24']", timeout=10_000)

    # filtering by tag in the page
    first.locator(".ptl-tag-filter").select_option("night")
    page.wait_for_selector(".ptl-labeltool[data-total='4']", timeout=10_000)
    first.locator(".ptl-tag-filter").select_option("")
    page.wait_for_selector(".ptl-labeltool[data-total='24']", timeout=10_000)

    # filtering by date (local calendar date of each image)
    dates = nb.eval("tool._table['date'].tolist()")
    lo, hi = sorted(dates)[5], sorted(dates)[15]
    first.locator(".ptl-date-from").fill(lo)
    first.locator(".ptl-date-to").fill(hi)
    n_in = sum(lo <= d <= hi for d in dates)
    page.wait_for_selector(f".ptl-labeltool[data-total='{n_in}']", timeout=10_000)
    # another process (this test) changes the label file: the open page picks it up by itself
    edit_user_labels(project, [ids[0]], add=["from_elsewhere"])
    first.locator(".ptl-tag-filter").select_option("")
    first.locator(".ptl-date-from").fill("")
    first.locator(".ptl-date-to").fill("")
    page.wait_for_selector(f".ptl-labeltool >> nth=0 >> .ptl-tile[data-id='{ids[0]}'] >> text=from_elsewhere",
                           timeout=15_000)
    nb.screenshot("labeltool", ".ptl-labeltool >> nth=0")
    nb.screenshot("labeltool_sessions", ".ptl-labeltool >> nth=1")
    assert real_errors(nb.console_errors) == []
