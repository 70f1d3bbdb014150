"""Draw the README's pictures from a finished project: a time-lapse frame and the alignment graph.

    python3 docs/make_figures.py demo/project

Writes docs/img/timelapse_frames.jpg (four panoramas of the time-lapse, all on the one canvas) and
docs/img/alignment_graph.png (nodes coloured by capture date, edge width by how many images' registration paths
use the edge, the reference as a large white dot, unregistered images in red), like the paper's Figure 1.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from ptl_core.project import Project
from ptl_core.registration.graph_arrays import cached_layout, load_graph
from ptl_core.stitch import panorama_table, read_panorama

OUT = Path(__file__).resolve().parent / "img"


def timelapse_frames(project: Project, n: int = 4, width: int = 480) -> np.ndarray:
    panos = panorama_table(project)
    labels = project.read("labels").groupby("session")[["sun_altitude"]].median()
    panos = panos.join(labels, on="session")
    day = panos[panos["sun_altitude"] > 5]
    pick = day.iloc[np.linspace(0, len(day) - 1, n).round().astype(int)] if len(day) >= n else panos.head(n)
    tiles = []
    for _, row in pick.iterrows():
        rgb, alpha = read_panorama(project, row)
        h = round(rgb.shape[0] * width / rgb.shape[1])
        tile = cv2.resize(np.asarray(rgb), (width, h), interpolation=cv2.INTER_AREA)
        when = pd.Timestamp(row["time"]).tz_convert("Europe/Zurich").strftime("%Y-%m-%d %H:%M")
        cv2.putText(tile, when, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(tile)
    rows = [np.hstack(tiles[i:i + 2]) for i in range(0, len(tiles), 2)]
    return np.vstack(rows)


def graph_picture(project: Project, size: int = 900) -> np.ndarray:
    graph = load_graph(project)
    xy = cached_layout(project, graph)
    lo, hi = xy.min(0), xy.max(0)
    pts = ((xy - lo) / np.maximum(hi - lo, 1e-9) * (size - 60) + 30).astype(np.int32)
    img = np.full((size, size, 3), 24, np.uint8)
    cat = project.read("catalog").set_index("image_id")
    t = pd.to_datetime(cat.loc[graph.image_id, "time"], utc=True)
    frac = ((t - t.min()) / max(t.max() - t.min(), pd.Timedelta(seconds=1))).to_numpy(float)
    colours = cv2.applyColorMap((frac * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)[:, 0]
    usage = graph.edge_usage
    for e in np.argsort(usage):
        a, b = pts[graph.edge_src[e]], pts[graph.edge_dst[e]]
        if graph.in_tree[e]:
            w = 1 + int(6 * np.sqrt(usage[e] / max(usage.max(), 1)))
            cv2.line(img, tuple(map(int, a)), tuple(map(int, b)), (200, 200, 200), w, cv2.LINE_AA)
        else:
            cv2.line(img, tuple(map(int, a)), tuple(map(int, b)), (70, 70, 70), 1, cv2.LINE_AA)
    for i, p in enumerate(pts):
        c = tuple(int(v) for v in colours[i]) if graph.registered[i] else (60, 60, 230)
        cv2.circle(img, tuple(map(int, p)), 5, c, -1, cv2.LINE_AA)
    for i in np.flatnonzero(graph.is_root):
        cv2.circle(img, tuple(map(int, pts[i])), 11, (255, 255, 255), -1, cv2.LINE_AA)
    return img[:, :, ::-1]  # BGR drawing -> RGB


def main(project_dir: str) -> None:
    project = Project(project_dir)
    OUT.mkdir(exist_ok=True)
    cv2.imwrite(str(OUT / "timelapse_frames.jpg"), timelapse_frames(project)[:, :, ::-1],
                [cv2.IMWRITE_JPEG_QUALITY, 88])
    cv2.imwrite(str(OUT / "alignment_graph.png"), graph_picture(project)[:, :, ::-1])
    print(f"wrote {OUT / 'timelapse_frames.jpg'} and {OUT / 'alignment_graph.png'}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "demo/project")
