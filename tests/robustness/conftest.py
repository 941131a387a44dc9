"""Fixtures of the reliability suite: the pristine inputs, built once per session."""

from __future__ import annotations

import pytest

from conftest import data_path

BAG = ("realsense_d435_bag", "unit-tests", "resources", "single_depth_color_640x480.bag")


@pytest.fixture(scope="session")
def pristine(tmp_path_factory):
    """:class:`robustness.corpus.Inputs`; the real D435 ``.bag`` is resolved (or skipped) on first use."""
    from robustness.corpus import build_inputs

    return build_inputs(tmp_path_factory.mktemp("pristine"), recording_source=lambda: data_path(*BAG))
