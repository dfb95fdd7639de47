import json
import zipfile

import numpy as np
import pytest

from perception.exceptions import RecordError
from perception.record import FORMAT_VERSION, ObjectRecord
from perception.references import register
from scenes.procedural import make_object


@pytest.fixture(scope="module")
def record():
    asset = make_object("mug", 1_000_003)
    return register(
        asset, 4, np.random.default_rng(0), crop_size=64, render_size=128,
        features=("matching", "matching+icp"),
    )  # fmt: skip


def test_record_holds_views_heatmaps_and_features_but_not_the_diameter(record):
    assert record.n_views == 4 and record.crop_size == 64
    assert record.heatmaps.shape == (4, 8, 64, 64)
    np.testing.assert_allclose(record.heatmaps.max(axis=(-2, -1)), 1.0)
    assert {"matching", "icp"} <= set(record.features)
    assert "diameter" not in json.dumps(record.meta)
    assert record.meta["timings_ms"]["total"] > 0


def test_record_save_load_round_trips(record, tmp_path):
    path = record.save(tmp_path / "rec")
    assert path.suffix == ".npz" and list(tmp_path.iterdir()) == [path]  # no temp file left
    back = ObjectRecord.load(path)
    assert back.name == record.name and back.symmetric == record.symmetric
    np.testing.assert_array_equal(back.box.min, record.box.min)
    for key in ("crops", "K_crops", "T_cam_obj", "masks", "depths"):
        np.testing.assert_array_equal(getattr(back, key), getattr(record, key))
    np.testing.assert_allclose(back.heatmaps, record.heatmaps, atol=1e-3)
    for est, feats in record.features.items():
        for k, a in feats.items():
            np.testing.assert_array_equal(back.features[est][k], a)
    assert back.meta == json.loads(json.dumps(record.meta))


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
