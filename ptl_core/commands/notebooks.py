"""Copy the tutorial notebooks (quickstart, registration, explore/label/filter, time splatting, your own photos)
into DIR, to open in JupyterLab (`pip install 'pocket-timelapse[lab]'`, then `jupyter lab DIR`).

The notebooks ship inside the package, so this works from a wheel install; in a clone it copies the clone's
notebooks/. Existing files in DIR are kept unless --force. Set PTL_PROJECT to a project folder to open it in
every notebook (`ptl run --demo DIR --lab` does that), else they build the synthetic demo next to DIR.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

QUICKSTART = "01_quickstart.ipynb"


def notebooks_dir() -> Path:
    """The folder holding the notebooks: a checkout's ``notebooks/``, else the copy shipped in the package.

    Raises ``FileNotFoundError`` naming both places when neither holds the quickstart.
    """
    here = Path(__file__).resolve().parents[1]  # ptl_core/
    for place in (here.parent / "notebooks", here / "notebooks"):
        if (place / QUICKSTART).is_file():
            return place
    raise FileNotFoundError(f"no notebooks in {here.parent / 'notebooks'} (a checkout) nor {here / 'notebooks'} "
                            "(an installed wheel): reinstall pocket-timelapse")


def copy_notebooks(dest: str | Path, force: bool = False) -> list[Path]:
    """Copy every ``*.ipynb`` of :func:`notebooks_dir` into ``dest`` (made if missing); returns the copies.

    A notebook already in ``dest`` is kept (it may hold the user's edits) unless ``force``.
    """
    src = notebooks_dir()
    dest = Path(dest).expanduser()
    if dest.exists() and not dest.is_dir():
        raise NotADirectoryError(f"{dest}: not a folder")
    dest.mkdir(parents=True, exist_ok=True)
    copied = []
    for nb in sorted(src.glob("*.ipynb")):
        target = dest / nb.name
        if target.exists() and not force:
            continue
        shutil.copyfile(nb, target)
        copied.append(target)
    return copied


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("dest", metavar="DIR", help="folder to copy the notebooks into (made if missing)")
    p.add_argument("--force", action="store_true", help="overwrite notebooks already in DIR")


def run(args: argparse.Namespace) -> int:
    copied = copy_notebooks(args.dest, force=args.force)
    dest = Path(args.dest).expanduser()
    kept = sorted(p.name for p in notebooks_dir().glob("*.ipynb") if dest / p.name not in copied)
    print(f"copied {len(copied)} notebooks into {dest}" + (f" (kept existing: {', '.join(kept)})" if kept else ""))
    print(f"open them with: jupyter lab {dest / QUICKSTART}")
    return 0
