"""The skin map on the simulated rig's own skin, captured through its camera at light and dark melanin levels
and degraded as photographs are (issue 16, item 8): dark skin is not lost to the dark-pixel floors, and the
backgrounds stay out. ``python bench/real_images.py`` prints the five-tone table."""

from __future__ import annotations

import pytest
from _labrig_testing.benches import load_bench


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    bench = load_bench("real_images")
    folder = tmp_path_factory.mktemp("tones")
    session = bench.sim_tone_session(folder, tones=(0.25, 2.4), sensor=(320, 240))
    return bench, bench.sim_tone_scenes(session, tones=(0.25, 2.4))


@pytest.mark.slow
@pytest.mark.parametrize("how", ["clean", "8-bit", "JPEG 75 4:2:0", "demosaiced"])
def test_light_and_dark_simulated_skin_are_found_and_backgrounds_left_out(scenes, how):
    bench, tone_scenes = scenes
    for melanin, rgb, truth in tone_scenes:
        recall, precision = bench.skin_map_scores(rgb, truth, how)
        # measured at 640 x 480: recall >= 0.955 and precision >= 0.988 for every tone and degradation
        assert recall >= 0.93, (melanin, how, recall)
        assert precision >= 0.97, (melanin, how, precision)
