"""The shipped model's accuracy against ground truth on scenes no model of ours trained or was chosen on: fresh
scenes of the default rig and of the held-out rig family (occupancy/sim/rig_family_heldout.json), served as
`occupancy serve` serves it, against OpenCV StereoSGBM on the same scenes and targets.

Training drew its scenes from seeds 0, 2 and 3 of the default rig and 101 and 102 of the default rig family, and
validation from seed 1 and seed 22 of the held-out family (docs/model.md); a scene is fixed by its seed and index
alone, so seed FRESH_SEED gives scenes none of them has seen. The bounds are the 3-view depth errors
measured on these scenes with 0.11.0 (docs/results.md; 0.12.0 measures within 0.1 mm of them), plus 17-30 % for
the next release to move in; the U-Net in int8 and the MLP as served (bf16 where the CPU computes it natively; the
figures are fp32's).
"""

from __future__ import annotations

import math

import pytest

from occupancy.evaluate import SGBM_NAME, run_eval
from occupancy.model_files import DEFAULT_MODEL_DIR

FRESH_SEED = 7
SCENES = 4
SETTING = "left_n3"  # the left eye at three evenly spaced head poses (L+M+R on the default rig)
# served in int8, default rig / held-out rigs: 0.11.0 19.3 / 76.6 mm, 0.12.0 19.4 / 76.7 mm (SGBM 24.7 / 128.7);
# 0.12.0 with the source views cropped to the workspace 19.4 / 78.0 mm (these 4 scenes; on 30 others 47.3 -> 34.9);
# 0.14.0 18.6 / 66.4 mm; 0.14.1 18.5 / 66.8 mm; 0.14.2 18.5 / 67.1 mm
BOUND_MM = {"default_rig": 25.0, "heldout_rigs": 90.0}
# left_lmr_pose_error with pose_refinement / left_lmr on the 4 fresh default-rig scenes: 0.12.0 21.4 / 19.4 mm = 1.11;
# with the table plane too: 20.9 / 19.4 mm = 1.08
POSE_ERROR_RATIO = 1.3
TABLE_POSE_ERROR_RATIO = 1.15  # the bar


@pytest.fixture(scope="module")
def fresh_datasets(tmp_path_factory):
    pytest.importorskip("pybullet")
    from occupancy.sim.family import HELDOUT_FAMILY
    from occupancy.sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("fresh")
    generate_dataset(root / "default_rig", SCENES, FRESH_SEED, workers=2)
    generate_dataset(root / "heldout_rigs", SCENES, FRESH_SEED, workers=2, family_path=HELDOUT_FAMILY)
    return root


@pytest.fixture(scope="module")
def stereo_rows(fresh_datasets):
    """kind -> {predictor: row} of SETTING on that kind's fresh scenes, the model served in int8 beside SGBM."""

    def rows(kind):
        results = run_eval(
            None,
            fresh_datasets / kind,
            split="all",
            settings=[SETTING],
            progress=False,
            served=str(DEFAULT_MODEL_DIR),
            onnx_precision="int8",
            psnr=False,  # the colour renders are nine tenths of a served scene's time, and no bound reads them
        )
        return {row["predictor"]: row for row in results["rows"] if row["setting"] == SETTING}

    return {kind: rows(kind) for kind in BOUND_MM}


@pytest.mark.parametrize("kind", sorted(BOUND_MM))
def test_the_shipped_model_beats_stereo_on_scenes_it_never_saw(stereo_rows, kind):
    rows = stereo_rows[kind]
    model_mm, sgbm_mm = 1000 * rows["model"]["mae_depth_m"], 1000 * rows[SGBM_NAME]["mae_depth_m"]
    assert rows["model"]["scenes"] == SCENES and math.isnan(rows["model"]["psnr"])  # psnr=False: not rendered
    assert model_mm <= BOUND_MM[kind], f"{kind}: 3-view depth MAE {model_mm:.1f} mm (SGBM {sgbm_mm:.1f} mm)"
    assert model_mm < sgbm_mm, f"{kind}: 3-view depth MAE {model_mm:.1f} mm, SGBM {sgbm_mm:.1f} mm"


def test_pose_refinement_recovers_most_of_a_calibration_error(fresh_datasets, stereo_rows):
    """Every source pose off by 2 mm / 0.3 deg: refined from the images, the shipped model's 3-view error stays
    within POSE_ERROR_RATIO of its error at exact poses (without refinement: 2.3x on the 20 eval scenes), and within
    TABLE_POSE_ERROR_RATIO when the refinement also knows the table top (z = 0 of the simulated world). At exact
    poses the refinement keeps the poses (test_pose_refinement), so the exact figure is SETTING's, whose views on
    the default rig are left_lmr's."""
    from occupancy.data import load_dataset, setting_cameras
    from occupancy.pose_refinement import PosePrior

    scenes = load_dataset(fresh_datasets / "default_rig", "all")
    assert all(sorted(setting_cameras(s, SETTING)) == sorted(setting_cameras(s, "left_lmr")) for s in scenes)

    def depth_mm(prior):
        results = run_eval(
            None,
            fresh_datasets / "default_rig",
            split="all",
            settings=["left_lmr_pose_error"],
            baselines=False,
            progress=False,
            served=str(DEFAULT_MODEL_DIR),
            onnx_precision="int8",
            pose_prior=prior,
            psnr=False,
        )
        return 1000 * results["rows"][0]["mae_depth_m"]

    exact_mm = 1000 * stereo_rows["default_rig"]["model"]["mae_depth_m"]
    perturbed_mm = depth_mm(PosePrior())
    table_mm = depth_mm(PosePrior(table_plane_world=(0.0, 0.0, 1.0, 0.0)))
    assert perturbed_mm <= POSE_ERROR_RATIO * exact_mm, f"{perturbed_mm:.1f} mm against {exact_mm:.1f} at exact poses"
    assert table_mm <= TABLE_POSE_ERROR_RATIO * exact_mm, f"{table_mm:.1f} mm against {exact_mm:.1f} at exact poses"
