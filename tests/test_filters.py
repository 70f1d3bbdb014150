"""The one filter language: sample_table joins everything per image, select evaluates expressions."""

from __future__ import annotations

from datetime import datetime

import pandas as pd
import pytest

from ptl_core.catalog import ingest
from ptl_core.filters import FilterError, sample_table, select, select_sessions, tag_column
from ptl_core.labels import LabelOptions, WeatherOptions, label_project
from ptl_core.project import Project

from .test_catalog import _jpeg


@pytest.fixture
def project(tmp_path):
    photos = tmp_path / "photos"
    for day, hour in enumerate([8, 13, 13, 19]):
        _jpeg(photos / f"d{day}.jpg", datetime(2024, 6, 1 + day, hour), "+02:00", gps=(46.52, 6.63), seed=day)
    ingest(photos, tmp_path / "p")
    proj = Project(tmp_path / "p")
    label_project(proj, LabelOptions(weather=WeatherOptions(offline=True)))
    proj.write("user_labels", pd.DataFrame({"image_id": [1, 2], "tags": ["Snow day,people", "people"],
                                            "note": ["", "busy"], "updated": pd.Timestamp.now(tz="UTC")}))
    return proj


def test_tag_column_names():
    assert tag_column("Snow day") == "tag_snow_day"
    assert tag_column(" construction-stage 2 ") == "tag_construction_stage_2"


def test_sample_table_joins_everything(project):
    df = sample_table(project)
    assert len(df) == 4
    assert {"sun_altitude", "time_of_day", "cloud_cover", "tag_snow_day", "tag_people", "note", "date",
            "registered"} <= set(df.columns)
    by_id = df.set_index("image_id")
    assert by_id["tag_people"].tolist() == [False, True, True, False]
    assert by_id.loc[2, "note"] == "busy"
    assert by_id.loc[0, "date"] == "2024-06-01"
    assert not df["registered"].any()  # no registration yet


def test_select_expressions(project):
    df = sample_table(project)
    assert select(df, "12 <= time_of_day <= 14")["image_id"].tolist() == [1, 2]
    assert select(df, "tag_people and not tag_snow_day")["image_id"].tolist() == [2]
    assert select(df, "sun_altitude > 50")["image_id"].tolist() == [1, 2]
    assert select(df, "date >= '2024-06-03'")["image_id"].tolist() == [2, 3]
    assert len(select(df, "tag_fog")) == 0  # a tag nobody used yet selects nothing
    assert len(select(df, "")) == 4
    assert select_sessions(df, "tag_people").tolist() == sorted(df.loc[df["tag_people"], "session"].unique())


def test_select_errors_are_clear(project):
    df = sample_table(project)
    with pytest.raises(FilterError, match="cannot evaluate filter 'nonsense_column > 3'.*Columns:"):
        select(df, "nonsense_column > 3")
    with pytest.raises(FilterError, match="True/False"):
        select(df, "time_of_day + 1")


# -- the safe language: nothing in a filter runs as Python ------------------------------------------------

@pytest.fixture
def table():
    return pd.DataFrame({
        "image_id": [0, 1, 2, 3], "session": [0, 1, 1, 2], "time_of_day": [8.0, 13.0, 15.5, 19.0],
        "cloud_cover": [10.0, float("nan"), 60.0, 25.0], "camera": ["Apple iPhone 15", "Pixel 8", "", "Apple X"],
        "image": ["2024/a.jpg", "2024/b.jpg", "2025/c.jpg", "IMG 0001 (1).jpg"],
        "registered": [True, True, False, True],
        "tag_snow": [False, True, False, False], "date": ["2024-06-01", "2024-06-02", "2025-01-01", "2025-02-02"],
    })


def _ids(df, where):
    return select(df, where)["image_id"].tolist()


def test_language_keeps_what_readme_docs_and_notebooks_use(table):
    assert _ids(table, "cloud_cover < 30 and 12 <= time_of_day <= 17 and not tag_snow") == []
    assert _ids(table, "12 <= time_of_day <= 17") == [1, 2]
    assert _ids(table, "cloud_cover < 40") == [0, 3]
    assert _ids(table, "registered and session == 1") == [1]
    assert _ids(table, "(time_of_day >= 19.0 or time_of_day <= 9.0)") == [0, 3]  # build_where's wrapped window
    assert _ids(table, "'2024-06-02' <= date <= '2024-12-31'") == [1]
    assert _ids(table, "tag_people") == []  # a tag nobody used yet
    assert _ids(table, "session in [0, 2]") == [0, 3] and _ids(table, "session not in (0, 2)") == [1, 2]
    assert _ids(table, "between(time_of_day, 13, 15.5)") == [1, 2]
    assert _ids(table, "contains(camera, 'iPhone') or startswith(image, '2025/')") == [0, 2]
    assert _ids(table, "isna(cloud_cover)") == [1] and _ids(table, "isna(camera)") == [2]
    assert _ids(table, "notna(cloud_cover) and time_of_day * 2 - 1 > 20 and -cloud_cover < -20") == [2, 3]
    assert _ids(table, "time_of_day % 2 == 1 or time_of_day ** 0.5 > 4") == [1, 3]
    assert _ids(table, "True") == [0, 1, 2, 3]


@pytest.mark.parametrize("where, part", [
    ('@os.system("touch PWNED") == 0', "@name"),
    ('@pd.io.common.os.system("touch PWNED") == 0', "@name"),
    ("camera.str.contains('x')", "attribute access is not allowed"),
    ("image.__class__.__mro__", "attribute access"),
    ("__import__('os').system('touch PWNED') == 0", "attribute access is not allowed"),
    ("__import__('os') == 0", "function '__import__' is not allowed"),
    ("eval('1') == 1", "function 'eval' is not allowed"),
    ("open('PWNED', 'w') == 1", "function 'open' is not allowed"),
    ("camera[0] == 'A'", "indexing is not allowed"),
    ("(lambda: 1)() == 1", "lambda is not allowed"),
    ("[c for c in camera] == 1", "a comprehension is not allowed"),
    ("(x := 1) == 1", "assignment"),
    ("session in {1, 2}", "a set is not allowed"),
    ("contains(camera, text='a')", "a keyword argument is not allowed"),
    ("contains(camera)", "takes 2 argument"),
    ("'a' * 10 ** 9 == 'a'", "arithmetic needs numbers"),
    ("session in [camera]", "a list may hold only"),
    ("time_of_day and registered", "not True/False per row"),
    ("session ==", "not a valid expression"),
    ("f'{camera}' == 'x'", "an f-string is not allowed"),
])
def test_language_refuses_everything_else_naming_the_part(table, where, part, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FilterError) as err:
        select(table, where)
    assert part in str(err.value)
    assert not (tmp_path / "PWNED").exists()


def test_language_bounds_size_and_numbers(table):
    with pytest.raises(FilterError, match="too long"):
        select(table, " or ".join(["registered"] * 600))
    # big powers are float arithmetic (inf), never an unbounded Python integer
    assert _ids(table, "9 ** 9 ** 9 > time_of_day") == [0, 1, 2, 3]


def test_widgets_use_the_same_safe_language(table, tmp_path, monkeypatch):
    from ptl_widgets import SampleExplorer

    monkeypatch.chdir(tmp_path)
    ex = SampleExplorer(table)
    assert ex.select("session == 1 and not tag_snow").tolist() == [2]
    with pytest.raises(FilterError, match="@name"):
        ex.select('@os.system("touch PWNED") == 0')
    assert not (tmp_path / "PWNED").exists()
