"""The IBVS baseline against Peter Corke's Machine Vision Toolbox (optional: skipped without it):
the interaction matrix equals ``CentralCamera.visjac_p`` and his classic 4-point example takes the
same steps (85 at λ = 0.08, 68 at 0.1) with our law as with his ``IBVS`` class."""

import sys

import pytest

from helpers import REPO

pytest.importorskip("machinevisiontoolbox")
sys.path.insert(0, str(REPO / "benchmarks"))

import corke_crosscheck  # noqa: E402


def test_interaction_matrix_and_classic_example_agree_with_corke(tmp_path):
    res = corke_crosscheck.main(tmp_path)
    assert res["interaction"]["max_rel_diff"] < 1e-12
    steps = {r["lam"]: (r["corke_steps"], r["ours_steps"]) for r in res["classic"]}
    assert steps == {0.08: (85, 85), 0.1: (68, 68)}
    assert all(r["max_pose_diff"] < 1e-9 and r["ours_final_px"] < 0.5 for r in res["classic"])
    assert (tmp_path / "corke_crosscheck.md").read_text().count("|") > 10
