import json
import os
import zipfile

import numpy as np
import pytest

from perception.estimators import make_estimator
from perception.exceptions import RecordError
from perception.record import FORMAT_VERSION, ObjectRecord
from perception.references import register
from perception.types import Detection, Query
from scenes.procedural import make_object


@pytest.fixture(scope="module")
def record():
    asset = make_object("mug", 1_000_003)
    return register(
        asset, 4, np.random.default_rng(0), crop_size=64, render_size=128,
        features=("matching", "rgbd"),
    )  # fmt: skip


def test_record_holds_views_heatmaps_and_features_but_not_the_diameter(record):
    assert record.n_views == 4 and record.crop_size == 64
    assert record.heatmaps.shape == (4, 8, 64, 64)
    np.testing.assert_allclose(record.heatmaps.max(axis=(-2, -1)), 1.0)
    assert {"matching", "rgbd"} <= set(record.features)
    assert "diameter" not in json.dumps(record.meta)
    assert record.meta["timings_ms"]["total"] > 0


def test_record_save_load_round_trips(record, tmp_path):
    path = record.save(tmp_path / "rec")
    assert path.suffix == ".npz" and list(tmp_path.iterdir()) == [path]  # no temp file left
    back = ObjectRecord.load(path)
    assert back.name == record.name
    np.testing.assert_array_equal(back.symmetry.turns, record.symmetry.turns)
    np.testing.assert_array_equal(back.symmetry.looks_same, record.symmetry.looks_same)
    assert back.symmetry.source == record.symmetry.source == "references"
    np.testing.assert_array_equal(back.box.min, record.box.min)
    for key in ("crops", "K_crops", "T_cam_obj", "masks", "depths"):
        np.testing.assert_array_equal(getattr(back, key), getattr(record, key))
    np.testing.assert_allclose(back.heatmaps, record.heatmaps, atol=1e-3)
    for est, feats in record.features.items():
        for k, a in feats.items():
            np.testing.assert_array_equal(back.features[est][k], a)
    assert back.meta == json.loads(json.dumps(record.meta))


@pytest.fixture(scope="module")
def can_record():
    asset = make_object("cylinder", 1_000_001, textured=False)
    return register(asset, 5, np.random.default_rng(0), crop_size=96, render_size=192, features=())


def test_a_record_holds_the_symmetry_its_registration_inferred_not_the_asset_flag(can_record):
    assert can_record.symmetry.source == "references"
    np.testing.assert_allclose(can_record.symmetry.axis(can_record.box), [0.0, 0.0, 1.0])
    assert "symmetric" not in json.dumps(can_record.meta)
    assert can_record.meta["timings_ms"]["symmetry"] > 0


def test_a_record_file_without_symmetries_loads_with_them_inferred(can_record, tmp_path):
    """A file from before records held their symmetries (and with the asset flag, here
    contradicting the shape, in its metadata as such files had it)."""
    path = can_record.save(tmp_path / "new")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("symmetry_")}
    meta = json.loads(str(arrays["meta_json"]))
    del meta["symmetry_source"]
    arrays["meta_json"] = np.array(json.dumps({**meta, "symmetric": False}))
    np.savez(tmp_path / "old.npz", **arrays)
    back = ObjectRecord.load(tmp_path / "old.npz")
    assert back.symmetry.source == "inferred on load (references)"
    np.testing.assert_array_equal(back.symmetry.turns, can_record.symmetry.turns)
    np.testing.assert_array_equal(back.symmetry.looks_same, can_record.symmetry.looks_same)


def test_loading_another_version_or_a_corrupt_file_is_a_clear_error(record, tmp_path):
    path = record.save(tmp_path / "rec.npz")
    with np.load(path) as z:
        data = dict(z)
    data["format_version"] = np.array(FORMAT_VERSION + 1)
    np.savez(tmp_path / "future.npz", **data)
    with pytest.raises(RecordError, match="version"):
        ObjectRecord.load(tmp_path / "future.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(RecordError, match="not a readable"):
        ObjectRecord.load(tmp_path / "junk.npz")
    with zipfile.ZipFile(tmp_path / "partial.npz", "w") as z:
        z.writestr("crops.npy", b"\x93NUMPY garbage")
    with pytest.raises(RecordError):
        ObjectRecord.load(tmp_path / "partial.npz")
    with pytest.raises(RecordError, match="no object record"):
        ObjectRecord.load(tmp_path / "missing.npz")


def test_loading_a_plain_npy_array_is_a_record_error(tmp_path):
    np.save(tmp_path / "x.npy", np.zeros(3))
    with pytest.raises(RecordError, match="single array, not an object record"):
        ObjectRecord.load(tmp_path / "x.npy")


def test_saved_record_gets_the_mode_a_new_file_gets_not_mkstemps_0600(record, tmp_path):
    old = os.umask(0o027)
    try:
        path = record.save(tmp_path / "rec.npz")
    finally:
        os.umask(old)
    assert os.stat(path).st_mode & 0o777 == 0o640


def _with_matching_features(record, tmp_path, **changes):
    """The record saved and loaded with its matching features changed (None: dropped)."""
    feats = {**record.features["matching"], **changes}
    feats = {k: a for k, a in feats.items() if a is not None}
    edited = record.with_features("matching", feats)
    return ObjectRecord.load(edited.save(tmp_path / "edited.npz"))


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"descriptors": None}, r"lacks matching features \['descriptors'\]"),
        ({"settings": None}, r"lacks matching features \['settings'\]"),
        ({"descriptors": np.zeros((5, 64), np.float32)}, "damaged matching features"),
        ({"view": np.full(5, 99, np.int32)}, "damaged matching features"),
    ],
)
def test_estimating_with_missing_or_damaged_features_says_register_again(
    record, tmp_path, changes, match
):
    loaded = _with_matching_features(record, tmp_path, **changes)
    rgb = np.zeros((128, 128, 3), np.uint8)
    K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 63.5], [0.0, 0.0, 1.0]])
    for name in ("matching", "oracle+sift"):
        with pytest.raises(RecordError, match=match) as info:
            est = make_estimator(name)
            if name.startswith("oracle"):
                est.set_ground_truth(record.T_cam_obj[0])
            est.estimate(Query(rgb, K, Detection([30.0, 30.0, 90.0, 90.0])), loaded)
        assert "features=('matching',)" in str(info.value)
