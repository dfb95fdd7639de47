"""eval_bop on a dataset exported from episodes: the oracle's poses come back exact, results
files written and replayed give the same records, a results file for another dataset is
refused, a detections JSON stands for the masks, and a model stands in for onboarding."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from perception.bop.dataset import BopDataset
from perception.bop.formats import (
    BopFormatError,
    read_detections,
    read_results,
    write_detections,
    write_results,
)
from perception.detection import detection_from_mask
from tasks.bop.eval_bop import eval_bop, summarize, write_bop_results
from tasks.bop.export import export_bop
from tasks.evaluation.config import EvalConfig
from tasks.evaluation.estimation import NOT_DETECTED
from tasks.exceptions import ConfigError

CONFIG = EvalConfig(
    estimators=("oracle",), episodes=2, clutter=3, image_size=(320, 240), n_refs=3,
    ref_size=128, grasp=False, seed=11,
)  # fmt: skip
KW = {"n_refs": 3, "ref_size": 128}


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory):
    out = tmp_path_factory.mktemp("evalbop") / "set"
    export_bop(CONFIG, out)
    return out


@pytest.fixture(scope="module")
def rgbd_rows(ds_path):
    return eval_bop(ds_path, ["oracle", "rgbd"], **KW)


def test_the_oracle_s_poses_score_zero_and_full_recall(rgbd_rows):
    oracle = [r for r in rgbd_rows if r["estimator"] == "oracle"]
    assert len(oracle) == CONFIG.episodes
    for r in oracle:
        assert r["adds_m"] < 1e-9 and r["mssd_m"] < 1e-9 and r["mspd_px"] < 1e-6
    s = summarize(rgbd_rows)["oracle"]["all"]
    assert s["AR_MSSD"] == s["AR_MSPD"] == s["AR_MSSD_bop24"] == 1.0
    assert s["adds_or_add_01d"] == 1.0


def test_vsd_of_the_oracle_is_zero_and_of_a_shifted_pose_is_not(ds_path, tmp_path):
    rows = eval_bop(ds_path, ["oracle"], vsd=True, max_targets=1, **KW)
    assert rows[0]["vsd"] == [0.0] * 10
    s = summarize(rows)["oracle"]["all"]
    assert s["AR_VSD"] == 1.0 and s["AR"] == 1.0
    ds = BopDataset(ds_path)
    T = np.asarray(rows[0]["T_cam_obj_est"])
    T[0, 3] += 0.5 * rows[0]["diameter_m"]  # half a diameter sideways
    p = write_results(tmp_path / f"x_{ds.name}-test.csv",
                      [{"scene_id": rows[0]["scene_id"], "im_id": 0, "obj_id": rows[0]["obj_id"],
                        "score": 1.0, "T_cam_obj": T}])  # fmt: skip
    (far,) = eval_bop(ds_path, [f"bop:{p}"], vsd=True, max_targets=1, **KW)
    assert min(far["vsd"]) > 0.3


def test_vsd_renders_with_the_image_s_own_k_when_pixels_are_not_square(ds_path, tmp_path):
    """An image of a camera with fx != fy and its principal point off the centre: its depth
    (here the target's model drawn with that K at its true pose) gives the oracle VSD 0, and
    a pose half a diameter off does not."""
    import json

    from perception.bop.formats import write_depth, write_mask
    from sim.object_view import ObjectViewRenderer
    from tasks.bop.eval_bop import _asset, _Object

    bad = tmp_path / "nonsquare"
    shutil.copytree(ds_path, bad)
    ds = BopDataset(bad)
    s, i, o = ds.targets()[0]
    scene = bad / "test" / f"{s:06d}"
    cams = json.loads((scene / "scene_camera.json").read_text())
    K = np.reshape(cams[str(i)]["cam_K"], (3, 3))
    K[0, 0] *= 1.15
    K[0, 2] -= 14.25
    K[1, 2] += 9.5
    cams[str(i)]["cam_K"] = K.reshape(-1).tolist()
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    inst = next(x for x in ds.image(s, i, masks=False).instances if x.obj_id == o)
    w, h = CONFIG.image_size
    with ObjectViewRenderer(_asset(ds, o, _Object(ds, o)), w, h, K=K, multisamples=0) as r:
        view = r.render(inst.T_cam_obj)
    write_depth(scene / "depth" / f"{i:06d}.png", view.depth, cams[str(i)]["depth_scale"])
    write_mask(scene / "mask_visib" / f"{i:06d}_{inst.gt_id:06d}.png", view.mask)
    (row,) = eval_bop(bad, ["oracle"], vsd=True, max_targets=1, **KW)
    assert row["vsd"] is not None and max(row["vsd"]) < 0.02  # the PNG's 0.1 mm steps aside
    T = np.asarray(row["T_cam_obj_est"])
    T[0, 3] += 0.5 * row["diameter_m"]
    row_off = {"scene_id": s, "im_id": i, "obj_id": o, "score": 1.0, "T_cam_obj": T}
    p = write_results(tmp_path / f"x_{ds.name}-test.csv", [row_off])
    (far,) = eval_bop(bad, [f"bop:{p}"], vsd=True, max_targets=1, **KW)
    assert min(far["vsd"]) > 0.3


def test_results_written_and_replayed_give_the_same_records(ds_path, rgbd_rows, tmp_path):
    ds = BopDataset(ds_path)
    paths = write_bop_results(rgbd_rows, tmp_path, ds.name)
    assert sorted(p.name for p in paths) == sorted(
        [f"oracle_{ds.name}-test.csv", f"rgbd_{ds.name}-test.csv"]
    )
    rgbd_csv = tmp_path / f"rgbd_{ds.name}-test.csv"
    replay = eval_bop(ds_path, [f"bop:{rgbd_csv}"], **KW)
    live = [r for r in rgbd_rows if r["estimator"] == "rgbd"]
    assert len(replay) == len(live)
    for a, b in zip(live, replay, strict=True):
        assert a["adds_or_add_01d"] == b["adds_or_add_01d"]
        for k in ("add_m", "adds_m", "mssd_m", "mspd_px"):
            assert a[k] == pytest.approx(b[k], abs=1e-9), k


def _oracle_csv(ds_path, rows, tmp_path, name=None):
    ds = BopDataset(ds_path)
    oracle = [r for r in rows if r["estimator"] == "oracle"]
    p = tmp_path / (name or f"mine_{ds.name}-test.csv")
    write_results(p, [{"scene_id": r["scene_id"], "im_id": 0, "obj_id": r["obj_id"],
                       "score": 1.0, "T_cam_obj": r["T_cam_obj_est"]} for r in oracle])  # fmt: skip
    return p


def test_a_missing_row_is_a_failed_estimate_with_its_reason(ds_path, rgbd_rows, tmp_path):
    p = _oracle_csv(ds_path, rgbd_rows, tmp_path)
    # a file for every target, graded on the first only
    assert len(eval_bop(ds_path, [f"bop:{p}"], max_targets=1, **KW)) == 1
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-1]) + "\n")  # drop the last target's row
    rows = eval_bop(ds_path, [f"bop:{p}"], **KW)
    assert rows[0]["mssd_m"] < 1e-6
    assert rows[-1]["T_cam_obj_est"] is None and "no row" in rows[-1]["failure"]
    assert rows[-1]["mssd_m"] is None and not rows[-1]["adds_or_add_01d"]


def test_a_results_file_for_another_dataset_is_refused(ds_path, rgbd_rows, tmp_path):
    p = _oracle_csv(ds_path, rgbd_rows, tmp_path)
    good = read_results(p)
    extra = {"scene_id": 7, "im_id": 0, "obj_id": good[0].obj_id, "score": 1.0,
             "T_cam_obj": good[0].T_cam_obj}  # fmt: skip
    unknown = {**extra, "scene_id": 0, "obj_id": 99999}
    for row, message in ((extra, "scene 7"), (unknown, "obj_id 99999")):
        q = tmp_path / f"x_{BopDataset(ds_path).name}-test.csv"
        base = [{"scene_id": r.scene_id, "im_id": r.im_id, "obj_id": r.obj_id, "score": 1.0,
                 "T_cam_obj": r.T_cam_obj} for r in good]  # fmt: skip
        write_results(q, [*base, row])
        with pytest.raises(BopFormatError, match=message):
            eval_bop(ds_path, [f"bop:{q}"], **KW)
    other = _oracle_csv(ds_path, rgbd_rows, tmp_path, name="mine_bg00000000-test.csv")
    with pytest.raises(ConfigError, match="another dataset"):
        eval_bop(ds_path, [f"bop:{other}"], **KW)


def test_detections_json_of_the_masks_gives_the_same_records(ds_path, rgbd_rows, tmp_path):
    ds = BopDataset(ds_path)
    dets = []
    for s, i, o in ds.targets():
        inst = next(x for x in ds.image(s, i).instances if x.obj_id == o)
        d = detection_from_mask(inst.mask_visib)
        dets.append({"scene_id": s, "im_id": i, "obj_id": o, "score": 0.9,
                     "box_xyxy": d.box_xyxy, "mask": d.mask})  # fmt: skip
    p = write_detections(tmp_path / f"cnos_{ds.name}-test.json", dets)
    # the detections an eval used, written out, are the same file's content
    used = tmp_path / "used.json"
    eval_bop(ds_path, ["oracle"], detections_out=used, **KW)
    a, b = read_detections(used), read_detections(p)
    assert [(x.scene_id, x.obj_id) for x in a] == [(x.scene_id, x.obj_id) for x in b]
    for x, y in zip(a, b, strict=True):
        assert np.allclose(x.box_xyxy, y.box_xyxy) and (x.mask == y.mask).all()
    rows = eval_bop(ds_path, ["rgbd"], detections=p, **KW)
    live = [r for r in rgbd_rows if r["estimator"] == "rgbd"]
    for a, b in zip(live, rows, strict=True):
        assert np.allclose(a["T_cam_obj_est"], b["T_cam_obj_est"], atol=1e-9)
    none = eval_bop(ds_path, ["oracle"], detections=write_detections(tmp_path / "e.json", []), **KW)
    assert all(r["failure"] == NOT_DETECTED for r in none)


def test_without_onboarding_the_object_is_registered_from_its_model(ds_path, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(ds_path, bare)
    shutil.rmtree(bare / "onboarding_static")
    rows = eval_bop(bare, ["oracle"], max_targets=1, **KW)
    assert len(rows) == 1 and rows[0]["mssd_m"] < 1e-9
