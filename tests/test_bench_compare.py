"""benchmarks/compare_pipeline.py: two bench_pipeline records paired scene by scene."""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import compare_pipeline as C  # noqa: E402


def _scene(seed, occ, compute, within=True, gain=True, first=False, psnr=21.0):
    return {"seed": seed, "occluders": occ, "valid": True, "observer": "left", "nearer_arm": "left",
            "first_in_process": first, "compute_s": compute,
            "timings_s": {"reconstruction": compute / 2, "initialisation": 1.0, "refinement": 1.0},
            "vis_reached": 0.9 if gain else 0.1, "vis_best_exploration": 0.5,
            "key_pixels_reached": 10 if gain else 1, "key_pixels_best_exploration": 5,
            "demo_view_error_m": 0.05 if within else 0.2, "demo_view_error_deg": 5.0,
            "refine_loss_init": 1.0, "refine_loss_final": 0.5, "heldout_psnr_reported_db": psnr,
            "heldout_psnr_aligned_db": psnr, "heldout_psnr_aligned_observed_db": psnr}


def _record(name, scenes):
    return {"benchmark": name, "config": {"config": name}, "provenance": {"commit": "c"}, "scenes": scenes}


def test_scenes_pair_by_seed_and_occlusion_and_the_first_scene_leaves_the_timings():
    a = _record("a", [_scene(0, True, 99.0, first=True), _scene(1, True, 10.0), _scene(2, True, 10.0),
                      _scene(0, False, 10.0), _scene(1, False, 10.0, within=False), _scene(7, False, 10.0)])
    # B: another order, 0.8x the steady compute, one no-occ scene flipped each way, scene 7 missing, 9 extra
    b = _record("b", [_scene(1, False, 8.0), _scene(0, False, 8.0, within=False), _scene(2, True, 8.0),
                      _scene(1, True, 8.0), _scene(0, True, 50.0, first=True), _scene(9, True, 8.0)])
    c = C.compare(a, b)
    assert c["paired_scenes"] == 5 and c["unpaired_scenes"] == [[7, False], [9, True]]
    within = next(r for r in c["rates"] if r["name"].startswith("no occ"))
    assert (within["scenes"], within["a"], within["b"], within["b_only"], within["a_only"]) == (2, 1, 1, 1, 1)
    assert within["mcnemar_p"] == pytest.approx(1.0)
    compute = next(r for r in c["numbers"] if r["name"].startswith("compute"))
    # seed 0 occluded is each process's first scene: out of the timings, in the rates
    assert compute["scenes"] == 4 and compute["b_over_a_of_medians"] == pytest.approx(0.8)
    assert compute["median_difference"] == pytest.approx(-2.0)
    psnr = next(r for r in c["numbers"] if r["name"] == "held-out PSNR aligned")
    assert psnr["scenes"] == 5 and psnr["wilcoxon_p"] == 1.0  # no difference at all
    assert "| compute (stages 2-7) (s) | 10.00 | 8.00 | 0.80 |" in C.markdown(c)


def test_records_without_a_shared_scene_are_refused():
    with pytest.raises(ValueError, match="share no scene"):
        C.compare(_record("a", [_scene(0, True, 1.0)]), _record("b", [_scene(0, False, 1.0)]))


def test_two_stores_pair_by_episode_and_count_the_moved_failures():
    import compare_stores as S

    def ep(camera, occ, episode, success, failure=None):
        return {"method": "tt", "camera": camera, "occlusion": occ, "task": "pick_mug", "episode": episode,
                "seed": 100 + episode, "success": success, "failure": None if success else failure}

    a = [ep("av", True, 0, True), ep("av", True, 1, False, "pose"), ep("av", True, 2, True),
         ep("static", False, 0, False, "transfer"), ep("static", False, 5, True)]
    b = [ep("av", True, 2, False, "transfer"), ep("av", True, 1, True), ep("av", True, 0, True),
         ep("static", False, 0, False, "transfer"), ep("av", False, 9, True)]
    c = S.compare(a, b)
    assert (c["paired"], c["only_a"], c["only_b"]) == (4, 1, 1)
    rows = {r["group"]: r for r in c["rows"]}
    av = rows["av, occluded"]
    assert (av["pairs"], av["a"], av["b"], av["b_only"], av["a_only"]) == (3, 2, 2, 1, 1)
    assert av["discordant"] == {"pose -> success": 1, "success -> transfer": 1}
    assert rows["all"]["pairs"] == 4 and rows["static, unoccluded"]["discordant"] == {}
    assert "| av, occluded | 3 | 2 | 2 | 1 / 1 | 1 |" in S.markdown(c, "a", "b")
