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
