"""Detectors served from another process: `boxgrasp serve NAME --detector` and
`make_detector("ws://HOST:PORT")` against it give the detections of the detector in process."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from perception.detectors import Frame, make_detector
from perception.estimators.base import make_estimator
from perception.exceptions import InvalidInputError, RemoteEstimatorError
from perception.references import render_query, render_references
from perception.registration import build_record
from scenes.procedural import TEST_SEEDS, make_object
from sim.object_view import ObjectViewRenderer

ROOT = Path(__file__).resolve().parents[2]

DETECTOR = textwrap.dedent(
    '''
    from perception.detection import detection_from_mask
    from perception.detectors import Detector

    class DepthBlob(Detector):
        """Whatever has depth (a rendered object alone): one detection, or none."""

        name, needs_depth = "depth_blob", True

        def __init__(self, score: float = 0.9):
            self.score = score

        def detect(self, frame, record, *, prior=None):
            if frame.depth is None or not (frame.depth > 0).any():
                return []
            d = detection_from_mask(frame.depth > 0)
            return [type(d)(d.box_xyxy, d.mask, self.score)]
    '''
)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    folder = tmp_path_factory.mktemp("detectors")
    (folder / "blob_33.py").write_text(DETECTOR)
    sys.path.insert(0, str(folder))
    asset = make_object("lblock", TEST_SEEDS[2])
    rng = np.random.default_rng(0)
    views = render_references(asset, 3, rng)
    record = build_record(views, rng, name=asset.name)
    with ObjectViewRenderer(asset, 320, 240) as r:
        v = render_query(r, asset, np.random.default_rng(5))
    env = {**os.environ, "PYTHONPATH": f"{folder}:{ROOT}"}
    procs, urls = [], {}
    for transport in ("ws", "tcp"):
        proc = subprocess.Popen(
            [sys.executable, "-m", "tasks.cli", "serve", "blob_33:DepthBlob", "--detector",
             "--port", "0", "--transport", transport, "--estimator-arg",
             "blob_33:DepthBlob.score=0.7"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
        )  # fmt: skip
        procs.append(proc)
        urls[transport] = proc.stdout.readline().split(" on ", 1)[1].split()[0]
    yield record, Frame(v.rgb, v.K, v.depth), urls
    for proc in procs:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    sys.path.remove(str(folder))


@pytest.mark.parametrize("transport", ["ws", "tcp"])
def test_a_served_detector_gives_the_in_process_detections(setup, transport):
    record, frame, urls = setup
    local = make_detector("blob_33:DepthBlob", score=0.7).detect(frame, record)
    remote = make_detector(urls[transport])
    got = remote.detect(frame, record, prior=np.eye(4))
    assert len(local) == len(got) == 1
    assert np.array_equal(local[0].box_xyxy, got[0].box_xyxy)
    assert np.array_equal(local[0].mask, got[0].mask) and got[0].score == 0.7
    empty = Frame(frame.rgb, frame.K, np.zeros_like(frame.depth))
    assert remote.detect(empty, record) == []
    with pytest.raises(InvalidInputError, match="Frame"):
        remote.detect((frame.rgb, frame.K), record)


def test_an_estimator_server_refuses_detect_and_a_detector_server_estimate(setup):
    record, frame, urls = setup
    with subprocess.Popen(
        [sys.executable, "-m", "tasks.cli", "serve", "oracle", "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ) as proc:  # fmt: skip
        try:
            url = proc.stdout.readline().split(" on ", 1)[1].split()[0]
            with pytest.raises(RemoteEstimatorError, match="unsupported.*serves no detector"):
                make_detector(url).detect(frame, record)
        finally:
            proc.kill()
            proc.stdout.close()
    from perception.detection import detection_from_mask
    from perception.types import Query

    query = Query(frame.rgb, frame.K, detection_from_mask(frame.depth > 0), frame.depth)
    with pytest.raises(RemoteEstimatorError, match="is a detector: send detect"):
        make_estimator(urls["ws"]).estimate(query, record)
