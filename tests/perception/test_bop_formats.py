"""BOP file formats: round trips (JSON, depth, masks, PLY, results CSV, detections with RLE)
and each malformed input refused with BopFormatError."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.bop import formats as bf
from perception.bop.formats import BopFormatError


def _pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform([-0.2, -0.2, 0.4], [0.2, 0.2, 1.2])
    return T


def test_gt_entry_round_trips_a_pose_in_millimetres():
    T = _pose(np.random.default_rng(0))
    e = bf.gt_entry(T, 3)
    assert e["obj_id"] == 3 and np.allclose(e["cam_t_m2c"], T[:3, 3] * 1e3)
    assert np.allclose(np.reshape(e["cam_R_m2c"], (3, 3)), T[:3, :3])  # row-major
    assert np.abs(bf.gt_pose(e["cam_R_m2c"], e["cam_t_m2c"]) - T).max() < 1e-12


def test_gt_pose_refuses_a_reflection_and_a_non_rotation():
    R = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(BopFormatError, match="reflection"):
        bf.gt_pose(R.reshape(-1), [0, 0, 500])
    with pytest.raises(BopFormatError, match="not a rotation"):
        bf.gt_pose((2 * np.eye(3)).reshape(-1), [0, 0, 500])
    with pytest.raises(BopFormatError, match="9 numbers"):
        bf.gt_pose([1, 0, 0, 0, 1, 0], [0, 0, 500])


def test_json_round_trip_and_corrupt_or_missing_json(tmp_path):
    p = bf.write_json(tmp_path / "scene_gt.json", {"0": [1, 2], "5": []})
    assert bf.read_json(p, int_keys=True) == {0: [1, 2], 5: []}
    assert not list(tmp_path.glob("*.tmp"))
    (tmp_path / "bad.json").write_text('{"0": [1, 2')
    with pytest.raises(BopFormatError, match="not valid JSON"):
        bf.read_json(tmp_path / "bad.json")
    with pytest.raises(BopFormatError, match="no such file"):
        bf.read_json(tmp_path / "none.json")
    (tmp_path / "keys.json").write_text('{"a": 1}')
    with pytest.raises(BopFormatError, match="integer image ids"):
        bf.read_json(tmp_path / "keys.json", int_keys=True)


def test_depth_round_trips_within_the_depth_scale_step(tmp_path):
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.3, 2.0, (24, 32)).astype(np.float32)
    depth[3, 4] = 0.0  # no reading stays no reading
    bf.write_depth(tmp_path / "d.png", depth, depth_scale=0.1)
    back = bf.read_depth(tmp_path / "d.png", depth_scale=0.1)
    assert back.shape == depth.shape and back.dtype == np.float32
    assert back[3, 4] == 0.0
    assert np.abs(back - depth).max() <= 0.5 * 0.1e-3 + 1e-7
    with pytest.raises(BopFormatError, match="larger depth_scale"):
        bf.write_depth(tmp_path / "far.png", np.full((4, 4), 7.0), depth_scale=0.1)


def test_rgb_and_mask_round_trip_and_a_missing_image(tmp_path):
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (10, 12, 3), dtype=np.uint8)
    mask = rng.random((10, 12)) > 0.5
    bf.write_rgb(tmp_path / "a.png", rgb)
    bf.write_mask(tmp_path / "m.png", mask)
    assert (bf.read_rgb(tmp_path / "a.png") == rgb).all()
    assert (bf.read_mask(tmp_path / "m.png") == mask).all()
    with pytest.raises(BopFormatError, match="missing or not an image"):
        bf.read_rgb(tmp_path / "none.png")


def test_ply_is_written_in_millimetres_and_read_back(tmp_path):
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.05, 0], [0, 0, 0.02]], np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    bf.write_ply(tmp_path / "obj_000001.ply", v, f, colors=np.full((4, 3), 200, np.uint8))
    vm, fm = bf.read_ply(tmp_path / "obj_000001.ply")
    assert np.allclose(vm, v * 1e3) and (fm == f).all()
    (tmp_path / "bad.ply").write_text("not a ply\n")
    with pytest.raises(BopFormatError):
        bf.read_ply(tmp_path / "bad.ply")


def _rows(n: int = 4) -> list[dict]:
    rng = np.random.default_rng(3)
    return [
        {"scene_id": i, "im_id": 0, "obj_id": 1 + i % 2, "score": 0.5 + 0.1 * i,
         "T_cam_obj": _pose(rng), "time": 0.25}
        for i in range(n)
    ]  # fmt: skip


def test_results_csv_round_trips_every_pose(tmp_path):
    rows = _rows()
    path = bf.write_results(tmp_path / "rgbd_bg1234abcd-test.csv", rows)
    back = bf.read_results(path)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in back] == [
        (r["scene_id"], r["im_id"], r["obj_id"]) for r in rows
    ]
    for r, b in zip(rows, back, strict=True):
        assert np.abs(b.T_cam_obj - r["T_cam_obj"]).max() < 1e-12
        assert b.score == r["score"] and b.time_s == 0.25
    assert bf.parse_result_name(path) == ("rgbd", "bg1234abcd", "test")
    assert bf.parse_result_name(tmp_path / "results.csv") is None


def _csv(tmp_path, lines: list[str]):
    p = tmp_path / "m_ds-test.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_results_csv_refuses_each_kind_of_bad_row(tmp_path):
    good = bf.write_results(tmp_path / "g.csv", _rows(2)).read_text().splitlines()
    header, row = good[0], good[1]
    f = row.split(",")
    cases = {
        "must be the header": ["scene_id,im_id,obj_id,score,R,t", row],
        "7 comma-separated": [header, ",".join(f[:6])],
        "invalid literal": [header, ",".join(["x"] + f[1:])],
        "NaN or inf": [header, ",".join(f[:5] + ["nan 0 500"] + f[6:])],
        "score is nan": [header, ",".join(f[:3] + ["nan"] + f[4:])],
        "not a rotation": [header, ",".join(f[:4] + [" ".join(["0.5"] * 9)] + f[5:])],
        "look like metres": [header, ",".join(f[:5] + ["0.01 0.02 0.5"] + f[6:])],
    }
    for message, lines in cases.items():
        with pytest.raises(BopFormatError, match=message):
            bf.read_results(_csv(tmp_path, lines))
    with pytest.raises(BopFormatError, match="line 3"):
        bf.read_results(_csv(tmp_path, [header, row, ",".join(f[:6])]))
    with pytest.raises(BopFormatError, match="no such results file"):
        bf.read_results(tmp_path / "none.csv")


def test_rle_uncompressed_and_compressed_decode_to_the_mask():
    mask = np.zeros((5, 7), bool)
    mask[1:3, 2:5] = True
    mask[4, 6] = True
    rle = bf.encode_rle(mask)
    assert rle["size"] == [5, 7] and sum(rle["counts"]) == 35
    assert (bf.decode_rle(rle) == mask).all()
    # COCO's compressed string, hand-encoded: a 2 x 2 mask all in is runs [0, 4] -> "04".
    assert bf.decode_rle({"counts": "04", "size": [2, 2]}).all()
    # runs [1, 2, 1] on 2 x 2: "121" (deltas only from the fourth run on)
    m = bf.decode_rle({"counts": "121", "size": [2, 2]})
    assert (m == [[False, True], [True, False]]).all()


@pytest.mark.parametrize(
    ("rle", "message"),
    [
        ({"counts": [1, 2]}, "RLE must be"),
        ({"counts": [1, 2], "size": [2]}, "size must be"),
        ({"counts": [1, -2, 5], "size": [2, 2]}, "negative run"),
        ({"counts": [1, 2], "size": [2, 2]}, "runs sum to 3"),
        ({"counts": "0\x7f", "size": [2, 2]}, "alphabet"),
        ({"counts": [1.5, 2.5], "size": [2, 2]}, "list of ints"),
    ],
)
def test_a_malformed_rle_is_refused(rle, message):
    with pytest.raises(BopFormatError, match=message):
        bf.decode_rle(rle)


def test_detections_round_trip_box_and_mask(tmp_path):
    mask = np.zeros((6, 8), bool)
    mask[1:4, 2:7] = True
    box = np.array([1.5, 0.5, 6.5, 3.5])  # continuous extent of columns 2..6, rows 1..3
    p = bf.write_detections(
        tmp_path / "cnos_ds-test.json",
        [{"scene_id": 2, "im_id": 0, "obj_id": 5, "score": 0.9, "box_xyxy": box, "mask": mask}],
    )
    raw = bf.read_json(p)
    assert raw[0]["bbox"] == [2.0, 1.0, 5.0, 3.0]
    (d,) = bf.read_detections(p)
    assert (d.scene_id, d.im_id, d.obj_id) == (2, 0, 5)
    assert np.allclose(d.box_xyxy, box) and (d.mask == mask).all()


def test_detections_file_with_a_malformed_entry_is_refused(tmp_path):
    p = tmp_path / "d.json"
    for body, message in [
        ('{"a": 1}', "JSON list"),
        ('[{"scene_id": 0, "image_id": 0, "bbox": [0, 0, 1, 1]}]', "missing"),
        ('[{"scene_id": 0, "image_id": 0, "category_id": 1, "bbox": [0, 0, -1, 1]}]', "bbox"),
        ('[{"scene_id": 0, "image_id": 0, "category_id": 1, "bbox": [0, 0, 1, 1],'
         ' "segmentation": {"counts": [1, 1], "size": [2, 2]}}]', "entry 0 segmentation"),
    ]:  # fmt: skip
        p.write_text(body)
        with pytest.raises(BopFormatError, match=message):
            bf.read_detections(p)
