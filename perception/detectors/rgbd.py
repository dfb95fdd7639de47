"""`rgbd`: a model-free detector of a registered object in an RGB-D frame.

From the object's record alone (its reference views and the object model fused from their
depth, `perception.object_model`), on a CPU, in four steps (measurements:
docs/experiments/detection.md, `benchmarks/bench_detection.py`):

1. segments (`perception.detectors.segments`): the support plane removed, the rest of the
   depth cut into pieces at depth jumps;
2. colour: a chromaticity histogram of the references' masked pixels, read per pixel (a
   colour the target shows often scores 1, one it never shows 0; shading changes
   brightness between the references' light and the scene's, not chromaticity); pixels in
   colours the target does not show are kept out of every fit and mask (a touching
   neighbour at the target's depth in another colour is cut off here);
3. shape: the best pieces by colour (`candidates` of them) are each fitted with a short
   `rgbd` hypothesis search (`perception.estimators.rgbd`, a coarse grid) on their
   target-coloured pixels (the first alone first: where its fit is confident and explains
   its piece, `early_stop`, the others are not fitted; else the others together); where
   a fit leaves much of its piece unexplained, the rest is
   fitted too (another object touching it at its depth: `residual_fits`); the best fit is
   searched again on every piece it touches, those of fits that put the
   object near it and those that fit within the object's size with its own (a target cut
   in pieces by an occluder, fitted whole: `_siblings`). The fitted model is drawn into the
   frame and the detection's mask is the readings whose depth the model explains: an
   occluder in front and a neighbour beside it are not explained, the two parts of a
   target cut by an occluder both are: one detection; the readings of its piece that the
   fitted model covers but, sitting turned, does not explain, the slivers along the mask
   that a fit a few millimetres off leaves out, and the outline readings the segmentation
   drops at a jump, are taken in (`_completed`);
4. decision (`fit_score`): geometry (the share of the model's unoccluded surface the depth
   confirms, of the piece the model explains, and of its outline where the seen surface
   does not go on past it: a larger object of the target's family) times the square root
   of appearance (`appearance`: the mask's colours carried into the references at the
   fitted pose, agreeing where the target has them, above what chance pairing gives for a
   printed target). The best fit's pose is then refined by the `rgbd` estimator's own
   fine stage, from it and, where it scores under `turns_below`, from it turned a quarter
   and a half turn about each box axis (the short fit of a target seen in part often sits
   a turn off; the colours tell), and
   judged again, and every fit's score is gated by its confidence (the
   estimator's: how close the model lies to the depth, how little of it is in free space).
   Last, a fit that may be kept is verified against what the fitted model predicts
   (`_verified`): its score falls where the seen surface goes on past its outline in any
   colour (a patch of a larger surface: a print on a neighbour's face), where the surface
   at its depth is in colours the target never shows (another object), and where the
   mask's colours do not come in the proportions the references show there
   (`colour_match`: a neighbour of the target's shape in another print, or plain).
   Detections below `min_score` are dropped: an empty list means not found, never a guess.

With a prior (the caller's T_cam_obj), pieces within the prior's projected box, grown by
half its size, are preferred; fits near it come first, kept
from a lower score (`prior_min_score`, `prior_conf_floor`). Close up (the wrist camera) the
model is drawn at a lower resolution, so that a voxel's many pixels leave no holes.

Failures, by input:
- RGB-only frame (depth None) or a depth map without one reading: `DepthRequiredError`
  (`needs_depth` is True: the detector has no colour-only fallback);
- a NaN-only depth map: `Frame` itself refuses it (`InvalidInputError`: no depth is None);
- a record without a fused model: `RecordError`, as the `rgbd` estimator raises.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from geometry import check_int, check_number
from perception.detection import mask_box
from perception.detectors.base import Detector, Frame
from perception.detectors.segments import (
    JUMP_M,
    JUMP_PER_M,
    Segments,
    back_project,
    segment_frame,
)
from perception.estimators.base import implausible_pose, stopwatch
from perception.estimators.rgbd import RGBDEstimator, SearchConfig
from perception.estimators.rgbd_search import fine_stage
from perception.exceptions import DepthRequiredError, InvalidInputError, RecordError
from perception.object_model import FEATURE_KEY, ObjectModel
from perception.observation import Observation, observe
from perception.pose_search import from_T_cam_obj, to_T_cam_obj
from perception.record import ObjectRecord
from perception.types import Detection, PoseEstimate, Query

__all__ = [
    "DetectorConfig",
    "RGBDDetector",
    "colour_table",
    "colour_match",
    "appearance",
    "fit_score",
    "plainness",
]

# The short fit: 12 viewpoints x 6 in-plane turns, two coarse rounds, a brief fine stage.
FIT_SEARCH = SearchConfig(
    subdivisions=0,
    inplane=6,
    rounds=((72, 64, 3), (12, 200, 3)),
    keep=3,
    fine_points=300,
    fine_iterations=5,
    fine_exact_iterations=1,
    appearance="none",
    free_turn_deg=(),
)

_BINS = 16  # chromaticity bins per axis


def _turn_matrices(step_deg: float = 30.0) -> np.ndarray:
    """[R, 3, 3]: the identity and the turns about each box axis by multiples of step_deg."""
    out = [np.eye(3)]
    for axis in range(3):
        for k in range(1, int(round(360 / step_deg))):
            w = np.deg2rad(k * step_deg)
            c, s = np.cos(w), np.sin(w)
            i, j = [a for a in range(3) if a != axis]
            S = np.eye(3)
            S[i, i], S[i, j], S[j, i], S[j, j] = c, -s, s, c
            out.append(S)
    return np.stack(out)


_TURNS = _turn_matrices()
# `_refine`'s extra starts: a quarter turn each way and a half turn about each box axis.
_START_TURNS = _TURNS[[k for k in range(1, len(_TURNS)) if (k - 1) % 11 in (2, 5, 8)]]
_CROSS3 = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_RING3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
_LEVELS = 32  # colour levels per channel of the lookup table (5 bits)
_DISC_PX = 6  # the largest disc a model point is drawn as (pixels of the buffer)
_GAP_FROM_PX = 100.0  # objects larger in the image than this get a gap before the ring
_GROW_PX = 4  # `_completed`: how far from the explained mask a sliver of its piece is taken
_GROW = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * _GROW_PX + 1, 2 * _GROW_PX + 1))
_THIN = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))  # a sliver: gone when opened
# (a pixel, its 4-neighbour) as slices of an image: the neighbour below, above, right, left
_NEIGHBOURS = (
    ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
    ((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
    ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
    ((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
)


@dataclass(frozen=True)
class DetectorConfig:
    """Settings of the `rgbd` detector.

    Attributes:
        candidates: pieces fitted, the best by appearance.
        min_area_px: the smallest piece that is a candidate.
        min_colour: the least colour score (mean per-pixel score) of a candidate piece.
        explain_m: a pixel's depth is explained by the fitted model within this distance
            (or 3 model voxels, whichever is more).
        min_score: a detection below this score is dropped (not found).
        plausible_colour: a pixel whose 5 x 5 neighbourhood's mean colour score is below
            this is in a colour the target does not show: out of its fit and its mask.
        ring_px: width of the ring around a fitted model's outline where the seen surface
            must not go on (see `_explained`).
        residual_fits: fits at most of what a fit leaves of its piece (3 px from its mask),
            where that is at least 30 % of the piece: another object touching it at its
            depth, in colours the target shows.
        agree_window_px: the colour agreement compares a reference colour with the observed
            ones in a (2 r + 1)^2 window about each point (0: the point's own pixel).
        ring_gap: close up, the outline ring starts this share of the object's size in
            pixels beyond `_GAP_FROM_PX` off the drawn outline (0: at the outline).
        prior_min_score: with a prior, a fit within `prior_reach_m` of it is kept from this
            score (before the confidence gate) on, and ranked first.
        prior_reach_m: how far from the prior's position a fit counts as near it.
        prior_conf_floor: the confidence gate's floor for a fit near the prior.
        complete_share: the thin slivers along the mask of a piece it explains at least
            this share of are taken into the detection's mask (`_completed`; 1.01 here and
            in whole_share: the mask is the explained readings alone).
        whole_share: the readings of a piece the mask covers at least this share of are
            taken in where the fitted model's silhouette covers them, in the target's
            colours (a fit that sits wrong on part of the object explains less of it than
            it covers; `_completed`; 1.01: none).
        sibling_extent: the refit also takes in the candidate pieces whose points lie
            within this many box diagonals of every point of the fit's piece (`_siblings`;
            0: none).
        refit_keep: the refit replaces the fit where it explains a fifth more pixels and
            scores at least this share of the fit's score (a fit of one part of an object
            explains its own piece better than the whole's fit explains the whole).
        early_stop: the first candidate is fitted alone first; where its fit scores at
            least this (`fit_score` before the confidence gate) and explains at least
            `early_explained` of its piece, the other candidates are not fitted (an easy
            frame; 1.01: every candidate is fitted, together).
        early_explained: the least share of its piece that fit must explain.
        refine: the best fits whose pose the `rgbd` estimator's own fine stage refines and
            that are judged again at the refined pose (0: none).
        refine_turns: the refinement also starts from the fit's pose turned a quarter and a
            half turn about each box axis (`_refine`).
        turn_cost_m: of the refined poses, those whose fine cost is within this of the
            least are judged (metres, as the fine stage's cost).
        turn_judged: at most this many of them, the cheapest first.
        turns_below: the turned starts are tried for a fit scoring under this only
            (`fit_score` before the confidence gate): the fit a turn off scores low, and a
            confident fit's turned starts move its score by a few hundredths (1.01: every
            fit; docs/experiments/detection.md, "Fifth round: time").
        split_area: a piece larger than this times the square of the target's box diagonal
            in pixels at its depth is replaced by its connected parts in the target's colours.
        plain_power, leak_power: the powers of the agreement (plain targets) and of
            1 - leak in `fit_score`.
        conf_floor, conf_width: a fit's confidence gates its score from conf_floor on,
            fully past conf_floor + conf_width (`fit_score`; 0: no gate).
        verify: a fit that may be kept is verified last (`_verified`): its score is
            multiplied by the two factors below (False: not verified).
        surface_leak_max, surface_leak_width: the factor of the outline leak in any colour
            (`_explained`): 1 up to surface_leak_max - surface_leak_width, 0 from
            surface_leak_max on (the fitted model is a patch of a larger surface: a print
            on a neighbour's face, the top of a can).
        foreign_max, foreign_width: the same for the share of the model's drawn pixels at
            its depth in colours the target does not show (`_explained`: another object
            where the model is).
        match_floor, match_width: the factor of the colour match (`colour_match`): 0 up to
            match_floor, 1 from match_floor + match_width on.
        search: the fit's hypothesis search.
    """

    candidates: int = 3
    min_area_px: int = 20
    min_colour: float = 0.2
    explain_m: float = 0.006
    min_score: float = 0.24
    plausible_colour: float = 0.05
    ring_px: int = 3
    residual_fits: int = 2
    agree_window_px: int = 0
    ring_gap: float = 0.05
    prior_min_score: float = 0.15
    refine: int = 1
    split_area: float = 1e9
    plain_power: float = 2.0
    leak_power: float = 2.0
    conf_floor: float = 0.65
    conf_width: float = 0.2
    prior_reach_m: float = 0.06
    prior_conf_floor: float = 0.5
    complete_share: float = 0.5
    whole_share: float = 0.5
    sibling_extent: float = 0.85
    refit_keep: float = 0.9
    early_stop: float = 0.5
    early_explained: float = 0.8

    refine_turns: bool = True
    turn_cost_m: float = 0.002
    turn_judged: int = 3
    turns_below: float = 0.55
    verify: bool = True
    surface_leak_max: float = 0.4
    surface_leak_width: float = 0.2
    foreign_max: float = 0.65
    foreign_width: float = 0.2
    match_floor: float = 0.3
    match_width: float = 0.2
    search: SearchConfig = FIT_SEARCH

    def __post_init__(self) -> None:
        check_int(self.candidates, "DetectorConfig.candidates", 1, 64, error=InvalidInputError)
        check_int(self.min_area_px, "DetectorConfig.min_area_px", 1, error=InvalidInputError)
        check_int(self.ring_px, "DetectorConfig.ring_px", 1, 20, error=InvalidInputError)
        check_int(self.refine, "DetectorConfig.refine", 0, 16, error=InvalidInputError)
        check_int(self.turn_judged, "DetectorConfig.turn_judged", 1, 10, error=InvalidInputError)
        check_number(self.turn_cost_m, "DetectorConfig.turn_cost_m", 0, error=InvalidInputError)
        check_number(
            self.turns_below, "DetectorConfig.turns_below", 0, 1.01, error=InvalidInputError
        )
        for key in ("refine_turns", "verify"):
            if not isinstance(getattr(self, key), bool):
                raise InvalidInputError(
                    f"DetectorConfig.{key} must be a bool, got {getattr(self, key)!r}"
                )
        for key in (
            "surface_leak_max", "surface_leak_width", "foreign_max", "foreign_width",
            "match_floor", "match_width",
        ):  # fmt: skip
            check_number(getattr(self, key), f"DetectorConfig.{key}", 0, 2, error=InvalidInputError)
        for key in ("surface_leak_width", "foreign_width", "match_width"):
            if getattr(self, key) <= 0:
                raise InvalidInputError(
                    f"DetectorConfig.{key} must be > 0, got {getattr(self, key)}"
                )
        check_int(
            self.agree_window_px, "DetectorConfig.agree_window_px", 0, 5, error=InvalidInputError
        )
        check_int(
            self.residual_fits, "DetectorConfig.residual_fits", 0, 16, error=InvalidInputError
        )
        for key in ("complete_share", "whole_share"):
            check_number(
                getattr(self, key), f"DetectorConfig.{key}", 0, 1.01, error=InvalidInputError
            )
        check_number(
            self.sibling_extent, "DetectorConfig.sibling_extent", 0, 4, error=InvalidInputError
        )
        for key in (
            "min_colour", "min_score", "plausible_colour", "ring_gap", "prior_min_score",
            "refit_keep",
        ):  # fmt: skip
            check_number(getattr(self, key), f"DetectorConfig.{key}", 0, 1, error=InvalidInputError)
        check_number(self.explain_m, "DetectorConfig.explain_m", 0, error=InvalidInputError)
        check_number(self.split_area, "DetectorConfig.split_area", 0, error=InvalidInputError)
        for key in ("plain_power", "leak_power", "conf_floor", "conf_width", "prior_conf_floor"):
            check_number(
                getattr(self, key), f"DetectorConfig.{key}", 0, 16, error=InvalidInputError
            )
        check_number(self.prior_reach_m, "DetectorConfig.prior_reach_m", 0, error=InvalidInputError)
        check_number(self.early_stop, "DetectorConfig.early_stop", 0, 1.01, error=InvalidInputError)
        check_number(
            self.early_explained, "DetectorConfig.early_explained", 0, 1, error=InvalidInputError
        )
        if not isinstance(self.search, SearchConfig):
            raise InvalidInputError("DetectorConfig.search must be a SearchConfig")


def colour_table(record: ObjectRecord) -> np.ndarray:
    """[32768] float32 in [0, 1]: how typical of the target each colour is, indexed by the
    colour's 5-bit levels (r >> 3) << 10 | (g >> 3) << 5 | b >> 3. The references' masked
    pixels fill a 16 x 16 chromaticity histogram (r / sum, g / sum, each channel + 8 so that
    dark pixels tend to grey), blurred by one bin; a colour scores its bin's count over the
    90th percentile of the occupied bins' counts, capped at 1."""
    pixels = record.crops[record.masks].reshape(-1, 3)
    hist = np.bincount(_chroma_bins(pixels), minlength=_BINS * _BINS).astype(np.float32)
    hist = cv2.GaussianBlur(hist.reshape(_BINS, _BINS), (5, 5), 1.0).ravel()
    occupied = hist[hist > 1e-3 * hist.max()]
    scale = np.percentile(occupied, 90) if len(occupied) else 1.0
    return np.minimum(hist[_level_bins()] / max(scale, 1e-9), 1.0).astype(np.float32)


def _level_bins() -> np.ndarray:
    """The chromaticity bin [32768] of each 5-bit colour (at its levels' centres), the same
    for every record: worked out once."""
    global _LEVEL_BINS
    if _LEVEL_BINS is None:
        levels = (np.arange(_LEVELS, dtype=np.int64) * 8 + 4).astype(np.uint8)
        r, g, b = np.meshgrid(levels, levels, levels, indexing="ij")
        _LEVEL_BINS = _chroma_bins(np.stack([r.ravel(), g.ravel(), b.ravel()], axis=1))
    return _LEVEL_BINS


_LEVEL_BINS: np.ndarray | None = None


def plainness(record: ObjectRecord, pairs: int = 4000) -> float:
    """How plain the target is, in [0, 1]: the chance that two of its references' masked
    pixels (a fixed sample of pairs) have chromaticities within 0.1 (L1) of each other; 1 for
    an object of one colour, about 0.1-0.3 for a printed one."""
    on = np.flatnonzero(record.masks)  # the masked pixels, in the order crops[masks] has them
    if len(on) < 2:
        return 1.0
    rng = np.random.default_rng(0)
    i, j = rng.integers(len(on), size=(2, pairs))
    # Only the sampled pixels' chromaticities (each pixel's own: the same as over them all).
    pixels = record.crops.reshape(-1, 3)
    ci, cj = (pixels[on[k]].astype(np.float64) + 8.0 for k in (i, j))
    ci, cj = ci / ci.sum(axis=1, keepdims=True), cj / cj.sum(axis=1, keepdims=True)
    return float((np.abs(ci - cj).sum(axis=1) < 0.1).mean())


def _chroma_bins(rgb: np.ndarray) -> np.ndarray:
    """Chromaticity bin [M] of colours rgb [M, 3] uint8."""
    c = rgb.astype(np.float32) + 8.0
    s = c.sum(axis=1)
    r = np.minimum((c[:, 0] / s * (_BINS / 0.75)).astype(np.int64), _BINS - 1)
    g = np.minimum((c[:, 1] / s * (_BINS / 0.75)).astype(np.int64), _BINS - 1)
    return r * _BINS + g


def _colour_index(rgb: np.ndarray) -> np.ndarray:
    """The lookup index [H, W] of each pixel of rgb [H, W, 3] uint8 (see `colour_table`)."""
    q = rgb >> 3
    return (q[..., 0].astype(np.uint16) << 10) | (q[..., 1].astype(np.uint16) << 5) | q[..., 2]


@dataclass(eq=False)
class _Fit:
    mask: np.ndarray  # [H, W] bool
    score: float
    T_cam_obj: np.ndarray
    features: dict[str, float]
    piece: np.ndarray  # [H, W] bool: the pixels it was fitted on
    near_prior: bool = False  # its position within `prior_reach_m` of the prior's
    # (references', observed) chromaticities [S, 3] of the mask's points at the best turn
    # (`_agreement`), for `_verified`
    colours: tuple[np.ndarray, np.ndarray] | None = None


class RGBDDetector(Detector):
    """Finds the registered object in an RGB-D frame (see the module docstring)."""

    name = "rgbd"
    needs_depth = True

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        if not isinstance(self.config, DetectorConfig):
            raise InvalidInputError(f"config must be a DetectorConfig, got {type(config).__name__}")
        self._fitter = RGBDEstimator(self.config.search)
        self._refiner = RGBDEstimator(SearchConfig(appearance="none"))
        self._cached: tuple[ObjectRecord, np.ndarray, ObjectModel, float] | None = None
        self._ref_pixels: tuple[ObjectRecord, np.ndarray, np.ndarray] | None = None
        # The frame's observations by piece (`_observe`), emptied by each `detect`.
        self._observations: dict[tuple, tuple[np.ndarray, Observation | str]] = {}
        self.timings_ms: dict[str, float] = {}
        self._timings: dict[str, float] = {}
        self.last_fits: list[_Fit] = []  # the last call's fits, for diagnostics

    def _state(self, record: ObjectRecord) -> tuple[np.ndarray, ObjectModel, float]:
        """(colour table, object model, plainness) of `record`, cached for the last one."""
        if self._cached is not None and self._cached[0] is record:
            return self._cached[1:]
        if not isinstance(record, ObjectRecord):
            raise InvalidInputError(f"record must be an ObjectRecord, got {type(record).__name__}")
        arrays = record.features.get(FEATURE_KEY)
        if arrays is None:
            raise RecordError(
                f"record {record.name!r} has no object model, which the rgbd detector needs; "
                "register it with features=(..., 'rgbd') (`boxgrasp register` caches it "
                "unless --box rgb)"
            )
        model = ObjectModel.from_arrays(arrays)
        self._cached = (record, colour_table(record), model, plainness(record))
        return self._cached[1:]

    def _reference_pixels(self, record: ObjectRecord) -> tuple[np.ndarray, np.ndarray]:
        """The references' depth [N, S * S] float32 (inf off their masks) and colours
        [N, S * S] int64 (r << 32 | g << 16 | b), flattened, cached for the last record
        (`_agreement`)."""
        if self._ref_pixels is not None and self._ref_pixels[0] is record:
            return self._ref_pixels[1:]
        n, s = record.n_views, record.crop_size
        depth = np.where(record.masks, record.depths, np.float32(np.inf)).reshape(n, s * s)
        rgb = record.crops.reshape(n, s * s, 3).astype(np.int64)
        packed = (rgb[..., 0] << 32) | (rgb[..., 1] << 16) | rgb[..., 2]
        self._ref_pixels = (record, depth, packed)
        return self._ref_pixels[1:]

    def detect(
        self, frame: Frame, record: ObjectRecord, *, prior: np.ndarray | None = None
    ) -> list[Detection]:
        """The target's detections in `frame`, best first; [] when it is not in view. The
        stages' milliseconds of the last call are in `timings_ms` (wall clock): "segments",
        "appearance" (the colour table and the candidates), "fit" (every fit, refit and
        refinement) and "total"; within "fit", summed over the fits: "fit: observe" (the
        piece's depth read for the search), "fit: search" (the short search), "fit: draw"
        (the model drawn into the frame, `_explained`), "fit: agreement" (the colours
        carried into the references) and "fit: refine" (the refinement's fine stage)."""
        if not isinstance(frame, Frame):
            raise InvalidInputError(f"frame must be a Frame, got {type(frame).__name__}")
        if frame.depth is None or not (frame.depth > 0).any():
            what = (
                "has no depth (an RGB-only camera)"
                if frame.depth is None
                else ("has a depth map without a single reading")
            )
            raise DepthRequiredError(
                f"the rgbd detector needs depth: the frame {what}; give the frame a depth map "
                "or use a detector that works on RGB alone"
            )
        if prior is not None:
            prior = np.asarray(prior, dtype=np.float64)
            if prior.shape != (4, 4) or not np.isfinite(prior).all():
                raise InvalidInputError(
                    f"prior must be a finite [4, 4] T_cam_obj, got {prior!r:.60}"
                )
        timings: dict[str, float] = {}
        self._timings = timings  # the steps below add their parts (`_fit`, `_judge`)
        self._observations = {}
        with stopwatch(timings, "total"):
            table, model, plain = self._state(record)
            with stopwatch(timings, "segments"):
                seg = segment_frame(frame.depth, frame.K)
            with stopwatch(timings, "appearance"):
                colour = table[_colour_index(frame.rgb)]
                # A colour the target shows (its 5 x 5 neighbourhood's mean: a texture's
                # rare pixel is not cut out of it).
                plausible = cv2.blur(colour, (5, 5)) >= self.config.plausible_colour
                picks = self._candidates(seg, colour, frame, record, prior)
            fits: list[_Fit] = []
            with stopwatch(timings, "fit"):
                extra = self.config.residual_fits
                regions = [pick & plausible for pick in picks]
                # The first candidate alone first, where the rest may be left out: a fit
                # that scores `early_stop` and explains its piece ends the round.
                early = self.config.early_stop <= 1.0 and len(regions) > 1
                searched = self._search_many(frame, record, regions[:1] if early else regions)
                for k, region in enumerate(regions):
                    if k == len(searched):
                        searched += self._search_many(frame, record, regions[k:])
                    est = searched[k]
                    fit = self._judged(frame, record, model, seg, colour, plausible, region, est)
                    if fit is None:
                        continue
                    fits.append(fit)
                    # A piece the fit leaves largely unexplained holds another object
                    # touching it at the same depth: the rest of the piece is fitted too.
                    rest = region & ~cv2.dilate(fit.mask.astype(np.uint8), _RING3).astype(bool)
                    least = max(self.config.min_area_px, 0.3 * np.count_nonzero(region))
                    if extra > 0 and np.count_nonzero(rest) >= least:
                        extra -= 1
                        fit = self._fit(frame, record, model, seg, colour, plausible, rest)
                        if fit is not None:
                            fits.append(fit)
                    elif early and k == 0 and self._confident(fit, plain):
                        break
                for fit in fits:
                    fit.features["plain"] = plain
                    fit.score = self._score(fit.features)
                if fits:
                    # The best fit's target searched again on every piece its mask
                    # touches: a target cut in pieces by an occluder is fitted whole.
                    best = max(fits, key=lambda f: f.score)
                    whole = self._refit(frame, record, model, seg, colour, plausible, best, fits)
                    if whole is not None:
                        whole.features["plain"] = plain
                        whole.score = self._score(whole.features)
                        larger = np.count_nonzero(whole.mask) >= 1.2 * np.count_nonzero(best.mask)
                        keep = self.config.refit_keep if larger else 1.0
                        if whole.score >= keep * best.score:
                            fits[fits.index(best)] = whole
                # The best fits' poses refined by the estimator's own fine stage, and judged
                # again there (with its confidence in the refined fit).
                for fit in sorted(fits, key=lambda f: -f.score)[: self.config.refine]:
                    better = self._refine(frame, record, model, seg, colour, plausible, fit, plain)
                    if better is not None:
                        fits[fits.index(fit)] = better
                # The fits' own confidence (the refined ones' from the fine stage) gates their
                # scores last: the ranking above is by the evidence of the short fits alone.
                if self.config.conf_floor > 0:
                    for fit in fits:
                        fit.score = self._score(fit.features, gated=True)
                # Last, the fits that may be kept are verified (`_verified`).
                if self.config.verify:
                    least = min(self.config.min_score, self.config.prior_min_score)
                    for fit in fits:
                        if self._score(fit.features) >= least:
                            fit.features["verified"] = self._verified(fit)
                            fit.score *= fit.features["verified"]
                if prior is not None:
                    for fit in fits:
                        step = np.linalg.norm(fit.T_cam_obj[:3, 3] - prior[:3, 3])
                        fit.near_prior = bool(step <= self.config.prior_reach_m)
                for fit in fits:
                    drawn = _silhouette(frame.K, model, fit.T_cam_obj, frame.depth.shape)
                    fit.mask = self._completed(fit.mask, seg, plausible, frame.depth, drawn)
            detections = self._decide(fits)
        self._observations = {}
        self.last_fits = fits
        self.timings_ms = timings
        return detections

    def _confident(self, fit: _Fit, plain: float) -> bool:
        """Whether the first candidate's fit ends the first round (`early_stop`): its score
        (before the confidence gate) at least early_stop, and it explains at least
        `early_explained` of its piece."""
        cfg = self.config
        features = dict(fit.features, plain=plain)
        return (
            features["piece_explained"] >= cfg.early_explained
            and self._score(features) >= cfg.early_stop
        )

    # -- the steps ---------------------------------------------------------------------------

    def _candidates(
        self,
        seg: Segments,
        colour: np.ndarray,
        frame: Frame,
        record: ObjectRecord,
        prior: np.ndarray | None,
    ) -> list[np.ndarray]:
        """The regions [H, W] bool to fit: pieces of at least min_area_px and min_colour, the
        best `candidates` by colour score (with a prior, those near its projection first). A
        piece larger than the target can look at its depth (the square of its box diagonal
        in pixels there, times `split_area`) holds other objects at the target's depth: its
        connected parts in the target's colours (5 x 5 mean colour score at least 0.3)
        stand in for it, each scored by its own colour."""
        cfg = self.config
        # The pieces' pixels alone (label 0, the rest of the frame, is never a candidate):
        # each piece's sums the same, in the same order, from a fraction of the frame.
        on = np.flatnonzero(seg.labels)
        flat = seg.labels.ravel()[on]
        n = seg.count + 1
        sums = np.bincount(flat, weights=colour.ravel()[on], minlength=n)
        score = sums / np.maximum(seg.areas, 1)
        ok = (seg.areas >= cfg.min_area_px) & (score >= cfg.min_colour)
        ok[0] = False
        depth_sums = np.bincount(flat, weights=frame.depth.ravel()[on], minlength=n)
        z = depth_sums / np.maximum(seg.areas, 1)
        span = float(max(frame.K[0, 0], frame.K[1, 1])) * record.box.diagonal / np.maximum(z, 1e-3)
        big = (seg.areas >= cfg.min_area_px) & (seg.areas > cfg.split_area * span**2)
        big[0] = False
        # A whole piece is kept as its label until it is chosen: its mask is made for the
        # `candidates` returned only (a frame holds dozens of pieces).
        regions: list[tuple[float, np.ndarray | int]] = []
        for label in np.flatnonzero(ok & ~big):
            regions.append((float(score[label]), int(label)))
        if big.any():
            strong = cv2.blur(colour, (5, 5)) >= 0.3
            for label in np.flatnonzero(big):
                part = ((seg.labels == label) & strong).astype(np.uint8)
                k, lab, stats, _ = cv2.connectedComponentsWithStats(part, connectivity=4)
                for j in range(1, k):
                    if stats[j, cv2.CC_STAT_AREA] < cfg.min_area_px:
                        continue
                    sub = lab == j
                    sub_score = float(colour[sub].mean())
                    if sub_score >= cfg.min_colour:
                        regions.append((sub_score, sub))
        if not regions:
            return []
        rank = np.array([r[0] for r in regions])
        if prior is not None:
            rank = rank + self._near_prior([r[1] for r in regions], seg, frame, record, prior)
        order = np.argsort(-rank, kind="stable")
        return [_region_mask(seg, regions[i][1]) for i in order[: cfg.candidates]]

    @staticmethod
    def _near_prior(
        regions: list[np.ndarray | int],
        seg: Segments,
        frame: Frame,
        record: ObjectRecord,
        prior: np.ndarray,
    ) -> np.ndarray:
        """[len(regions)] 1.0 for the regions (masks [H, W] bool, or labels of `seg`'s pieces)
        with a pixel in the prior's projected box grown by half its size, else 0."""
        corners = record.box.corners()
        p = corners @ prior[:3, :3].T + prior[:3, 3]
        if (p[:, 2] <= 0).any():
            return np.zeros(len(regions))
        uv = p[:, :2] / p[:, 2:] * [frame.K[0, 0], frame.K[1, 1]] + frame.K[:2, 2]
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        grow = 0.5 * (hi - lo)
        h, w = frame.depth.shape
        u0, v0 = np.clip(np.floor(lo - grow), 0, [w, h]).astype(int)
        u1, v1 = np.clip(np.ceil(hi + grow) + 1, 0, [w, h]).astype(int)
        inside = np.unique(seg.labels[v0:v1, u0:u1])
        return np.array(
            [
                float(r[v0:v1, u0:u1].any() if isinstance(r, np.ndarray) else r in inside)
                for r in regions
            ]
        )

    def _fit(
        self,
        frame: Frame,
        record: ObjectRecord,
        model: ObjectModel,
        seg: Segments,
        colour: np.ndarray,
        plausible: np.ndarray,
        piece: np.ndarray,
    ) -> _Fit | None:
        """The model fitted to the pixels `piece` [H, W] bool (of one segment, in a colour
        the target shows), its explained mask and its features (None where the fit fails).
        The short search starts from its rotation grid alone: no prior or earlier fit seeds
        it (until the estimator kept seeds beside the grid, they were dropped there, and
        the detector was measured so; seeding the refit from the best fit's pose then lost
        2 of seed 52's 100 heavy-occlusion targets: docs/experiments/detection.md)."""
        with stopwatch(self._timings, "fit: observe"):
            observed = self._observed(frame, record, piece)
        if observed is None:
            return None
        query, obs = observed
        with stopwatch(self._timings, "fit: search"):
            est = self._fitter.search(query, record, observation=obs)
        return self._judged(frame, record, model, seg, colour, plausible, piece, est)

    def _observed(
        self, frame: Frame, record: ObjectRecord, piece: np.ndarray
    ) -> tuple[Query, Observation] | None:
        """The query of the pixels `piece` [H, W] bool and the short search's observation of
        it; None for a piece under `min_area_px` or without an observation."""
        if np.count_nonzero(piece) < self.config.min_area_px:
            return None
        query = Query(frame.rgb, frame.K, Detection(mask_box(piece), piece), frame.depth)
        obs = self._observe(query, record, piece, self._fitter.config)
        return None if isinstance(obs, str) else (query, obs)

    def _search_many(
        self, frame: Frame, record: ObjectRecord, pieces: list[np.ndarray]
    ) -> list[PoseEstimate | None]:
        """The short search of each piece [H, W] bool, as `_fit` runs it, all of them in one
        `RGBDEstimator.search_many` (each estimate the same as its own search's; a piece
        alone by `search`, skipping the batch's stacking); None for a piece too small or
        without an observation."""
        out: list[PoseEstimate | None] = [None] * len(pieces)
        queries, observations, which = [], [], []
        with stopwatch(self._timings, "fit: observe"):
            for i, piece in enumerate(pieces):
                observed = self._observed(frame, record, piece)
                if observed is not None:
                    queries.append(observed[0])
                    observations.append(observed[1])
                    which.append(i)
        if queries:
            with stopwatch(self._timings, "fit: search"):
                if len(queries) == 1:  # the same estimate, without the batch's stacking
                    found = [self._fitter.search(queries[0], record, observation=observations[0])]
                else:
                    found = self._fitter.search_many(queries, record, observations=observations)
            for i, est in zip(which, found, strict=True):
                out[i] = est
        return out

    def _judged(
        self,
        frame: Frame,
        record: ObjectRecord,
        model: ObjectModel,
        seg: Segments,
        colour: np.ndarray,
        plausible: np.ndarray,
        piece: np.ndarray,
        est: PoseEstimate | None,
    ) -> _Fit | None:
        """`_judge` of the searched estimate `est` of `piece` (None where there is none or
        it failed)."""
        if est is None or not est.ok:
            return None
        T = np.asarray(est.T_cam_obj, dtype=np.float64)
        return self._judge(frame, record, model, seg, colour, plausible, piece, T, est.confidence)

    def _judge(
        self,
        frame: Frame,
        record: ObjectRecord,
        model: ObjectModel,
        seg: Segments,
        colour: np.ndarray,
        plausible: np.ndarray,
        piece: np.ndarray,
        T: np.ndarray,
        confidence: float,
    ) -> _Fit | None:
        """The fit of the model at pose T [4, 4] to `piece`: its explained mask and its
        features (None where it explains too little)."""
        with stopwatch(self._timings, "fit: draw"):
            mask, confirmed, leak, leak_any, foreign = self._explained(
                frame, model, seg, plausible, T
            )
        if np.count_nonzero(mask) < self.config.min_area_px:
            return None
        colour_score = float(colour[_mask_pixels(mask)].mean())  # colour[mask], from its box
        piece_px = np.count_nonzero(piece)
        piece_explained = float(np.count_nonzero(mask & piece) / max(piece_px, 1))
        with stopwatch(self._timings, "fit: agreement"):
            agree, chance, seen, colours = self._agreement(frame, record, model, mask, T)
        features = {
            "colour": colour_score,
            "confirmed": confirmed,
            "piece_explained": piece_explained,
            "leak": leak,
            "leak_any": leak_any,
            "foreign": foreign,
            "agree": agree,
            "chance": chance,
            "seen": seen,
            "confidence": float(confidence),
            "area": float(np.count_nonzero(mask)),
            "piece_px": float(piece_px),
        }
        # Scored in `detect`, with the plainness.
        return _Fit(mask, 0.0, T, features, piece, colours=colours)

    def _refine(
        self,
        frame: Frame,
        record: ObjectRecord,
        model: ObjectModel,
        seg: Segments,
        colour: np.ndarray,
        plausible: np.ndarray,
        fit: _Fit,
        plain: float,
    ) -> _Fit | None:
        """`fit` with its pose refined by the `rgbd` estimator's own fine stage (its default
        settings: more points and steps than the short fit's) on the same piece, judged
        again and scored (plainness `plain`); None where the refinement fails. With
        `refine_turns`, for a fit scoring under `turns_below` (its score before the gate),
        the fine stage also starts from the pose turned by a quarter and a
        half turn about each box axis (through the box centre): the short fit of a target
        seen in part often sits a quarter or half turn off (a box, a wedge or an L-block
        whose visible faces fit either way), which the geometry barely tells apart but the
        colours do; of the refined poses whose fine cost lies within `turn_cost_m` of the
        least, the one scoring best (`fit_score`, its confidence gate included) is kept."""
        cfg_d = self.config
        piece = fit.piece
        query = Query(frame.rgb, frame.K, Detection(mask_box(piece), piece), frame.depth)
        est = self._refiner
        cfg = est.config
        # The fine stage reads no grid viewpoint: the short fit's index serves where it
        # samples the model alike (one index a record, not two).
        same = self._fitter.config.model_samples == cfg.model_samples
        index = (self._fitter if same else est).model_index(record)
        obs = self._observe(query, record, piece, cfg)
        if isinstance(obs, str):
            return None
        starts = [fit.T_cam_obj]
        if cfg_d.refine_turns and fit.score < cfg_d.turns_below:
            c = np.asarray(record.box.center, dtype=np.float64)
            for S in _START_TURNS:
                about = np.eye(4)
                about[:3, :3] = S
                about[:3, 3] = c - S @ c
                starts.append(fit.T_cam_obj @ about)
        A, b = (np.stack(x) for x in zip(*(from_T_cam_obj(T) for T in starts), strict=True))
        with stopwatch(self._timings, "fit: refine"):
            fine = fine_stage(obs, index, A, b, cfg)
        order = np.argsort(fine.cost, kind="stable")
        close = [int(h) for h in order if fine.cost[h] <= fine.cost[order[0]] + cfg_d.turn_cost_m]
        best: _Fit | None = None
        for h in close[: cfg_d.turn_judged]:
            T = to_T_cam_obj(fine.A[h], fine.b[h])
            if implausible_pose(T, frame.K, query.detection, record) is not None:
                continue
            fit_q = float(np.exp(-float(fine.fit[h]) / (2.0 * index.model.voxel_m)))
            conf = fit_q * (1.0 - float(fine.free[h]))
            out = self._judge(frame, record, model, seg, colour, plausible, piece, T, conf)
            if out is None:
                continue
            out.features["refined"] = 1.0
            out.features["plain"] = plain
            out.score = self._score(out.features)
            if best is None or self._score(out.features, gated=True) > self._score(
                best.features, gated=True
            ):
                best = out
        return best

    def _observe(
        self, query: Query, record: ObjectRecord, piece: np.ndarray, cfg: SearchConfig
    ) -> Observation | str:
        """`observe` of the query on `piece` with cfg's erosion and smoothing, kept for the
        frame: the refinement reads the same piece's observation again."""
        key = (id(piece), cfg.mask_erosion_px, cfg.smooth_above_m)
        hit = self._observations.get(key)
        if hit is not None and hit[0] is piece:
            return hit[1]
        obs = observe(query, record, cfg.mask_erosion_px, cfg.smooth_above_m)
        self._observations[key] = (piece, obs)
        return obs

    def _refit(
        self,
        frame: Frame,
        record: ObjectRecord,
        model: ObjectModel,
        seg: Segments,
        colour: np.ndarray,
        plausible: np.ndarray,
        fit: _Fit,
        fits: list[_Fit],
    ) -> _Fit | None:
        """`fit`'s target searched again on its piece, the pieces its mask touches (at least
        `min_area_px` of each) and those of the other fits that put the object within half
        its box diagonal of it, where these add a fifth to the pixels it was fitted on, and
        its `_siblings` (each a part of the object however small); None where they add
        less and there are none, or the fit fails."""
        counts = np.bincount(seg.labels[fit.mask], minlength=seg.count + 1)
        counts[0] = 0
        union = fit.piece | (
            _labelled(seg, np.flatnonzero(counts >= self.config.min_area_px)) & plausible
        )
        reach = 0.5 * float(np.linalg.norm(record.box.max - record.box.min))
        for other in fits:
            if (
                other is not fit
                and np.linalg.norm(other.T_cam_obj[:3, 3] - fit.T_cam_obj[:3, 3]) < reach
            ):
                union |= other.piece
        siblings = self._siblings(frame, record, seg, colour, plausible, fit) & ~fit.piece
        if np.count_nonzero(union) < 1.2 * np.count_nonzero(fit.piece) and not siblings.any():
            return None
        union |= siblings
        return self._fit(frame, record, model, seg, colour, plausible, union)

    def _siblings(
        self,
        frame: Frame,
        record: ObjectRecord,
        seg: Segments,
        colour: np.ndarray,
        plausible: np.ndarray,
        fit: _Fit,
        n_points: int = 150,
    ) -> np.ndarray:
        """[H, W] bool: the pixels, in the target's colours, of the pieces that may be other
        parts of the fitted object cut off by an occluder: candidates by size and colour
        (as `_candidates`) within the box diagonal of the fit's piece in the image (at its
        depth), together with it no larger than the box's largest face looks there, where
        no two points of the piece and the fit's piece (`n_points` of each,
        the 95th percentile of their distances) lie farther apart than `sibling_extent`
        box diagonals: together they fit in the object. The short fit of one part of an
        object cut in pieces can sit centimetres off (an L-block's arm taken for a bar),
        so the test is on the pieces' points, not the fitted pose."""
        cfg = self.config
        out = np.zeros(seg.labels.shape, bool)
        if cfg.sibling_extent <= 0:
            return out
        diag = cfg.sibling_extent * float(record.box.diagonal)
        v, u = _mask_pixels(fit.piece)  # np.nonzero's order, from the piece's box
        if len(u) < cfg.min_area_px:
            return out
        sel = np.linspace(0, len(u) - 1, min(n_points, len(u))).astype(np.intp)
        q = back_project(u[sel], v[sel], frame.depth[v[sel], u[sel]], frame.K)
        r_px = (
            float(max(frame.K[0, 0], frame.K[1, 1])) * diag / max(float(np.median(q[:, 2])), 1e-3)
        )
        h, w = seg.labels.shape
        u0, u1 = int(max(u.min() - r_px, 0)), int(min(u.max() + r_px + 1, w))
        v0, v1 = int(max(v.min() - r_px, 0)), int(min(v.max() + r_px + 1, h))
        # Together no larger than the object's largest face can look at their depth.
        ext = np.sort(np.asarray(record.box.max) - np.asarray(record.box.min))
        f2 = float(frame.K[0, 0] * frame.K[1, 1]) / max(float(np.median(q[:, 2])), 1e-3) ** 2
        room = f2 * float(ext[1] * ext[2]) - len(u)
        near = np.unique(seg.labels[v0:v1, u0:u1])
        near = near[(near > 0) & (seg.areas[near] >= cfg.min_area_px)]
        own = np.unique(seg.labels[v, u])
        for label in near[~np.isin(near, own)]:
            # The label's pixels from its bounding box (in np.nonzero's order).
            c0, r0, bw, bh = seg.boxes[label] if seg.boxes is not None else (0, 0, w, h)
            box = (slice(r0, r0 + bh), slice(c0, c0 + bw))
            piece = (seg.labels[box] == label) & plausible[box]
            pv, pu = np.nonzero(piece)
            pv, pu = pv + r0, pu + c0
            if len(pu) < cfg.min_area_px or len(pu) > room:
                continue
            if colour[pv, pu].mean() < cfg.min_colour:
                continue
            sel = np.linspace(0, len(pu) - 1, min(n_points, len(pu))).astype(np.intp)
            p = back_project(pu[sel], pv[sel], frame.depth[pv[sel], pu[sel]], frame.K)
            far = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)
            if np.percentile(far, 95) <= diag:
                out[box] |= piece
        return out

    def _completed(
        self,
        mask: np.ndarray,
        seg: Segments,
        plausible: np.ndarray,
        depth: np.ndarray,
        drawn: np.ndarray | None = None,
    ) -> np.ndarray:
        """`mask` [H, W] bool with the readings along it that are the target's too, in the
        target's colours: (0) the readings of a piece it covers at least `whole_share` of
        that the fitted model's silhouette `drawn` [H, W] bool covers (`_silhouette`, one
        pixel in from its outline);
        (1) the thin slivers (under 5 px wide, within 4 px of it) of the
        pieces it explains at least `complete_share` of, where the fitted model sits a few
        millimetres off (the short fit's error on an object partly hidden, along its
        outline); a wider rest of a piece is another object (one touching it at its
        depth, in its colours) and stays out; (2) the readings of its outline that the
        segmentation leaves out where it cuts at a depth jump (`segment_frame` drops the
        pixel on one side of a jump), a 4-neighbour of the mask within the jump's
        tolerance of its depth (depth [H, W] metres)."""
        share, whole_share = self.config.complete_share, self.config.whole_share
        if min(share, whole_share) > 1.0 or not mask.any():
            return mask
        counts = np.bincount(seg.labels[mask], minlength=seg.count + 1)
        counts[0] = 0
        areas = np.maximum(seg.areas, 1)
        # A fit that sits wrong on part of the object (a box turned, a mug's handle off)
        # explains less of its piece than its silhouette covers, and the pose search given
        # that mask finds the same wrong pose again: the piece's readings under the
        # silhouette are taken in (docs/experiments/detection.md, "The mask's extent").
        # A neighbour in the piece, at the target's depth and in its colours, lies outside
        # the silhouette of a fit that is right, and stays out: the silhouette one pixel in
        # from its outline, whose discs reach a pixel or two past the model.
        taken = np.flatnonzero((counts > 0) & (counts >= whole_share * areas))
        under = np.zeros_like(mask)
        if len(taken) and drawn is not None:
            inner = cv2.erode(drawn.astype(np.uint8), _CROSS3).astype(bool)
            under = _labelled(seg, taken) & inner
        ys, xs = np.nonzero(mask | under)
        h, w = mask.shape
        v0, v1 = max(ys.min() - _GROW_PX, 0), min(ys.max() + _GROW_PX + 1, h)
        u0, u1 = max(xs.min() - _GROW_PX, 0), min(xs.max() + _GROW_PX + 1, w)
        m = mask[v0:v1, u0:u1]
        labels = seg.labels[v0:v1, u0:u1]
        # As in `_explained`: one pixel in from where the colours stop being the target's.
        colour_ok = cv2.erode(plausible[v0:v1, u0:u1].astype(np.uint8), _CROSS3).astype(bool)
        out = m.copy()
        whole = np.flatnonzero((counts > 0) & (counts >= share * areas))
        if len(whole):
            rest = np.isin(labels, whole) & colour_ok & ~m
            opened = cv2.morphologyEx(rest.astype(np.uint8), cv2.MORPH_OPEN, _THIN)
            near = cv2.dilate(m.astype(np.uint8), _GROW).astype(bool)
            out |= rest & ~opened.astype(bool) & near
        out |= under[v0:v1, u0:u1] & colour_ok
        z = depth[v0:v1, u0:u1]
        edge = seg.foreground[v0:v1, u0:u1] & (labels == 0) & colour_ok & ~out
        tol = JUMP_M + 4.0 * seg.noise_m + JUMP_PER_M * z
        src = out.copy()
        for here, there in _NEIGHBOURS:
            out[here] |= edge[here] & src[there] & (np.abs(z[here] - z[there]) <= tol[here])
        full = mask.copy()
        full[v0:v1, u0:u1] = out
        return full

    def _agreement(
        self,
        frame: Frame,
        record: ObjectRecord,
        model: ObjectModel,
        mask: np.ndarray,
        T: np.ndarray,
        n_points: int = 400,
    ) -> tuple[float, float, float, tuple[np.ndarray, np.ndarray] | None]:
        """(agreement, chance, seen, colours) of the mask's colours with the references' at the
        fitted pose T: the share of up to `n_points` mask pixels whose chromaticity lies within 0.1
        (L1) of the references' mean colour at the same point of the object, counted over
        the points some reference sees (at least half of them), at the best of the pose's
        turns about the box axes by multiples of 30 degrees (the short fit leaves a can's spin
        and a box's half turns to chance); chance: the same with the reference colours paired
        with the points at random (what a region in the target's dominant colour earns
        whatever the pose); seen: the share of points some reference sees at that turn;
        colours: (the references' mean, the observed) chromaticities [S, 3] of the seen points
        at that turn (None where under 10 are seen)."""
        v, u = _mask_pixels(mask)
        if len(u) > n_points:
            sel = np.linspace(0, len(u) - 1, n_points).astype(np.intp)
            u, v = u[sel], v[sel]
        p = back_project(u, v, frame.depth[v, u], frame.K)
        c = record.box.center
        x = (p - T[:3, 3]) @ T[:3, :3] - c  # object frame, about the box centre [M, 3]
        # The turns of x as planes [R, M] (einsum "rij,mj->rmi", written out: the same sums).
        x0, x1, x2 = (np.ascontiguousarray(x[:, k]) for k in range(3))
        X = [
            (_TURNS[:, i, 0, None] * x0 + _TURNS[:, i, 1, None] * x1 + _TURNS[:, i, 2, None] * x2)
            + c[i]
            for i in range(3)
        ]
        R, M = X[0].shape
        packed = np.zeros((R, M), np.int64)  # the colours' sums, 16 bits a channel
        count = np.zeros((R, M), np.int64)
        s = record.crop_size
        tol = max(3.0 * model.voxel_m, 0.01)
        ref_depth, ref_rgb = self._reference_pixels(record)
        for j in range(record.n_views):
            Tj = record.T_cam_obj[j]
            Rj, tj = Tj[:3, :3], Tj[:3, 3]
            q0, q1, q2 = (
                X[0] * Rj[k, 0] + X[1] * Rj[k, 1] + X[2] * Rj[k, 2] + tj[k] for k in range(3)
            )
            K = record.K_crops[j]
            z = np.maximum(q2, 1e-6)
            uu = np.rint(K[0, 0] * q0 / z + K[0, 2]).astype(np.intp)
            vv = np.rint(K[1, 1] * q1 / z + K[1, 2]).astype(np.intp)
            # Read unsigned, a negative pixel lies past s: one comparison a coordinate.
            ok = (uu.view(np.uintp) < s) & (vv.view(np.uintp) < s)
            flat = vv * s + uu
            flat[~ok] = 0
            # Off the reference's mask its depth reads inf: never within tol.
            hit = ok & (np.abs(ref_depth[j][flat] - z) < tol)
            packed += ref_rgb[j][flat] * hit
            count += hit
        # Only the (turn, point) pairs some reference sees are compared: row-major, each
        # turn's seen points in their order.
        seen = np.flatnonzero(count)
        rows, cols = np.divmod(seen, M)
        n_seen = np.bincount(rows, minlength=R)
        # Whole numbers: the same sums as adding the colours channel by channel; the colours
        # as planes [S] (r, g, b).
        tot = packed.ravel()[seen]
        n = count.ravel()[seen].astype(np.float64)
        ref = [(tot >> 32) / n + 8.0, ((tot >> 16) & 0xFFFF) / n + 8.0, (tot & 0xFFFF) / n + 8.0]
        total = (ref[0] + ref[1]) + ref[2]
        ref = [c / total for c in ref]
        # Each point's observed colours in a (2 r + 1)^2 window: the fit's pose error of a
        # pixel or two does not read as a print that is not there.
        r = self.config.agree_window_px
        h, w = mask.shape
        d = np.arange(-r, r + 1)
        vv = np.clip(v[:, None, None] + d[None, :, None], 0, h - 1)
        uu = np.clip(u[:, None, None] + d[None, None, :], 0, w - 1)
        rgb = frame.rgb[vv, uu].reshape(len(u), -1, 3).astype(np.float64) + 8.0  # [M, W, 3]
        obs = [rgb[..., k] for k in range(3)]
        total = (obs[0] + obs[1]) + obs[2]
        obs = [c / total for c in obs]  # [M, W] each
        close = _near_colours(ref, obs, cols)  # [S]
        agree = np.bincount(rows[close], minlength=R) / np.maximum(n_seen, 0.5 * M)
        best = int(np.argmax(agree))
        if n_seen[best] < 10:
            return 0.0, 0.0, float(n_seen[best] / M), None
        on = rows == best
        ref_b = [c[on] for c in ref]
        cols_b = cols[on]
        chances = []
        for k in (3, 2, 4):  # the reference colours paired with the points at random, thrice
            shift = len(cols_b) // k
            shuffled = [np.roll(c, shift) for c in ref_b]
            chances.append(float(_near_colours(shuffled, obs, cols_b).mean()))
        colours = (
            np.stack(ref_b, axis=1),
            np.stack([o[cols_b, o.shape[1] // 2] for o in obs], axis=1),
        )
        return float(agree[best]), float(np.mean(chances)), float(n_seen[best] / M), colours

    def _explained(
        self,
        frame: Frame,
        model: ObjectModel,
        seg: Segments,
        plausible: np.ndarray,
        T: np.ndarray,
    ) -> tuple[np.ndarray, float, float, float, float]:
        """(mask [H, W] bool of the readings the model at pose T explains, the share of the
        model's unoccluded drawn pixels the depth confirms, the share of the readings in a
        ring `ring_px` wide around the drawn silhouette that continue its surface in the
        target's colours, the same in any colour, the share of the drawn pixels whose
        reading the model explains but for its colour that are in colours the target does
        not show: `foreign`). The
        model's camera-facing points are drawn as discs a voxel wide into a depth buffer; a
        pixel is explained where its reading lies within the tolerance of the buffer, off the
        support plane, in a colour the target shows; a drawn pixel is unoccluded where the
        reading is not in front of the buffer by more than it. A ring pixel continues the
        surface where its reading, off the plane and in the target's colours, lies within
        the tolerance of the nearest drawn depth: the object seen goes on past the model's
        outline, so it is a larger one (of the target's family) or the model sits wrong on
        it; the target's own outline meets the table, a jump or another colour."""
        K = frame.K
        depth = frame.depth
        h, w = depth.shape
        p = model.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        n = model.normals.astype(np.float64) @ T[:3, :3].T
        front = ((p * n).sum(axis=1) < 0) & (p[:, 2] > 1e-3)
        p = p[front]
        if len(p) < 10:
            return np.zeros((h, w), bool), 0.0, 0.0, 0.0, 0.0
        u = np.rint(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(np.intp)
        v = np.rint(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(np.intp)
        radius = int(max(np.ceil(0.75 * model.voxel_m * K[0, 0] / np.median(p[:, 2])), 1))
        # Close up (the object over `GAP_FROM_PX` pixels across) the ring starts `gap`
        # pixels off the outline, a share of the size beyond that: a close object's pose
        # error of a few millimetres is many pixels.
        span = float(np.sqrt(max(u.max() - u.min(), 1) * max(v.max() - v.min(), 1)))
        gap = int(self.config.ring_gap * max(span - _GAP_FROM_PX, 0.0))
        reach = radius + gap + self.config.ring_px
        u0, v0 = max(u.min() - reach, 0), max(v.min() - reach, 0)
        u1, v1 = min(u.max() + reach + 1, w), min(v.max() + reach + 1, h)
        if u1 <= u0 or v1 <= v0:
            return np.zeros((h, w), bool), 0.0, 0.0, 0.0, 0.0
        inside = (u >= u0) & (u < u1) & (v >= v0) & (v < v1)
        # Close up a voxel spans many pixels: the points are drawn at 1 / s of the
        # resolution (discs of at most `_DISC_PX` there) and the buffer scaled back up.
        s = max(int(np.ceil(radius / _DISC_PX)), 1)
        bh, bw = -(-(v1 - v0) // s), -(-(u1 - u0) // s)
        buf = np.full((bh, bw), np.inf, dtype=np.float32)
        iv, iu = (v[inside] - v0) // s, (u[inside] - u0) // s
        np.minimum.at(buf, (iv, iu), p[inside, 2].astype(np.float32))
        k = 2 * int(np.ceil(radius / s)) + 1
        buf = cv2.erode(buf, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        if s > 1:
            buf = np.repeat(np.repeat(buf, s, axis=0), s, axis=1)[: v1 - v0, : u1 - u0]
        drawn = np.isfinite(buf)
        tol = max(self.config.explain_m, 3.0 * model.voxel_m, 4.0 * seg.noise_m)
        z = depth[v0:v1, u0:u1]
        read = z > 0
        off_plane = ~seg.on_plane[v0:v1, u0:u1]
        # One pixel in from where the colours stop being the target's: the 5 x 5 mean that
        # keeps a print's rare pixels also reaches two pixels into a touching neighbour.
        colour_ok = cv2.erode(plausible[v0:v1, u0:u1].astype(np.uint8), _CROSS3).astype(bool)
        at_depth = drawn & read & (np.abs(z - buf) <= tol) & off_plane
        explained = at_depth & colour_ok
        seen_past = drawn & read & (z > buf + tol)  # the camera sees behind the model
        r = gap + self.config.ring_px
        ring_k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * r + 1, 2 * r + 1))
        nearest = cv2.erode(buf, ring_k)  # the least drawn depth within r pixels
        ring = np.isfinite(nearest) & read
        if gap > 0:
            gap_k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * gap + 1, 2 * gap + 1))
            ring &= ~np.isfinite(cv2.erode(buf, gap_k))
        else:
            ring &= ~drawn
        goes_on = ring & off_plane & (np.abs(z - nearest) <= 2.0 * tol)
        continues = goes_on & colour_ok
        mask = np.zeros((h, w), bool)
        mask[v0:v1, u0:u1] = explained
        n_exp, n_past, n_ring = int(explained.sum()), int(seen_past.sum()), max(int(ring.sum()), 1)
        leak, leak_any = int(continues.sum()) / n_ring, int(goes_on.sum()) / n_ring
        n_at = int(at_depth.sum())
        foreign = (n_at - n_exp) / max(n_at, 1)
        return mask, n_exp / max(n_exp + n_past, 1), leak, leak_any, foreign

    def _verified(self, fit: _Fit) -> float:
        """The factor in [0, 1] of a fit's score from three checks of what the fitted model
        predicts against what the frame shows (docs/experiments/detection.md, "Fifth
        round"): the outline leak in any colour (`leak_any`: where the seen surface goes on
        past much of the model's outline at its depth, whatever its colour, the model is a
        patch of a larger surface, a print on a neighbour's face or the top of a can, not an
        object), the foreign colours where the model is (`foreign`: much of the surface
        found at the model's depth is in colours the target never shows: another object)
        and the colour match (`colour_match` of the references' colours at the mask's
        points with the observed ones: a neighbour of the target's shape in a print of other
        colours or proportions, or plain where the target is printed, matches little even
        where its colours agree at some points). Sets features["match"]."""
        cfg = self.config
        match = 0.0 if fit.colours is None else colour_match(*fit.colours)
        fit.features["match"] = match
        leak = fit.features["leak_any"]
        by_leak = np.clip((cfg.surface_leak_max - leak) / cfg.surface_leak_width, 0.0, 1.0)
        by_match = np.clip((match - cfg.match_floor) / cfg.match_width, 0.0, 1.0)
        foreign = fit.features["foreign"]
        by_foreign = np.clip((cfg.foreign_max - foreign) / cfg.foreign_width, 0.0, 1.0)
        return float(by_leak * by_foreign * by_match)

    def _score(self, features: dict[str, float], gated: bool = False) -> float:
        """`fit_score` with this detector's powers (and its confidence gate where gated)."""
        cfg = self.config
        floor = cfg.conf_floor if gated else 0.0
        return fit_score(features, cfg.plain_power, cfg.leak_power, floor, cfg.conf_width)

    def _decide(self, fits: list[_Fit]) -> list[Detection]:
        """Detections of the fits scoring at least min_score, best first, a fit dropped
        where its mask mostly repeats a better one's (IoU over 0.5). The fits near a prior
        come first, scored with the confidence gate from prior_conf_floor (the prior says
        much of what the fit's confidence says) and kept from prior_min_score."""
        cfg = self.config
        ranked = []
        for fit in fits:
            if fit.near_prior:
                floor = min(cfg.prior_conf_floor, cfg.conf_floor)
                score = fit_score(
                    fit.features, cfg.plain_power, cfg.leak_power, floor, cfg.conf_width
                ) * fit.features.get("verified", 1.0)
                keep = cfg.prior_min_score
            else:
                score, keep = fit.score, cfg.min_score
            if score >= keep:
                ranked.append((not fit.near_prior, -score, fit))
        kept: list[tuple[float, _Fit]] = []
        for _, neg, fit in sorted(ranked, key=lambda r: r[:2]):
            if any(_iou(fit.mask, k.mask) > 0.5 for _, k in kept):
                continue
            kept.append((-neg, fit))
        return [Detection(mask_box(f.mask), f.mask, float(s)) for s, f in kept]


def colour_match(ref: np.ndarray, obs: np.ndarray, n_points: int = 200, tol: float = 0.1) -> float:
    """The share in [0, 1] of up to `n_points` points (evenly spaced) whose colours pair one
    to one within `tol` (L1 chromaticity): the references' colours ref [S, 3] at the points
    with the observed ones obs [S, 3] (each row a chromaticity, summing to 1), paired by the
    assignment of least total distance (each distance capped at tol). Unlike the agreement
    point by point it asks whether the observed colours come in the proportions the target
    shows there, whatever their places: a pose a pixel or a turn off keeps it, a neighbour in
    one of a printed target's colours, or plain where it is printed, does not."""
    if len(ref) == 0:
        return 0.0
    sel = np.linspace(0, len(ref) - 1, min(n_points, len(ref))).astype(np.intp)
    dist = np.abs(ref[sel][:, None, :] - obs[sel][None, :, :]).sum(-1)
    rows, cols = linear_sum_assignment(np.minimum(dist, tol))
    return float((dist[rows, cols] < tol).mean())


def appearance(f: dict[str, float], plain_power: float = 1.0) -> float:
    """How much the fit's colours say it is the target, in [0, 1], from its features
    (`RGBDDetector._fit`): for a plain target (plainness p near 1) the agreement itself
    (raised to `plain_power`: a plain target's own colours agree almost everywhere, another
    object's in a similar colour only in part), for a printed one the agreement above
    chance, (agree - chance) / (1 - chance), which a region in the print's dominant colour
    does not earn; weighed by p in between."""
    p = f["plain"]
    above = max(f["agree"] - f["chance"], 0.0) / max(1.0 - f["chance"], 1e-3)
    return p * f["agree"] ** plain_power + (1.0 - p) * above


def fit_score(
    f: dict[str, float],
    plain_power: float = 1.0,
    leak_power: float = 2.0,
    conf_floor: float = 0.0,
    conf_width: float = 0.2,
) -> float:
    """A fit's score in [0, 1] from its features (`RGBDDetector._fit`): the share of the
    model the depth confirms x the square root of the share of its piece it explains x
    (1 - the share of its outline the surface goes on past)^leak_power x the square root of
    its `appearance`; with conf_floor > 0, times clip((confidence - conf_floor) /
    conf_width, 0, 1), where confidence is the fit's own (the `rgbd` estimator's: how close
    the model lies to the depth and how little of it is in free space)."""
    geometry = f["confirmed"] * np.sqrt(f["piece_explained"]) * (1.0 - f["leak"]) ** leak_power
    score = geometry * np.sqrt(appearance(f, plain_power))
    if conf_floor > 0:
        score *= np.clip((f["confidence"] - conf_floor) / max(conf_width, 1e-6), 0.0, 1.0)
    return float(np.clip(score, 0.0, 1.0))


def _silhouette(
    K: np.ndarray, model: ObjectModel, T: np.ndarray, shape: tuple[int, ...]
) -> np.ndarray:
    """[H, W] bool: the pixels the object model at pose T_cam_obj [4, 4] covers in an image
    of `shape` (H, W) with intrinsics K [3, 3], its points drawn as discs a voxel wide (at
    a lower resolution close up, as `RGBDDetector._explained` draws them)."""
    h, w = shape[:2]
    out = np.zeros((h, w), bool)
    p = model.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    p = p[p[:, 2] > 1e-3]
    if len(p) == 0:
        return out
    u = np.rint(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(np.intp)
    v = np.rint(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(np.intp)
    radius = int(max(np.ceil(0.75 * model.voxel_m * K[0, 0] / np.median(p[:, 2])), 1))
    u0, v0 = max(u.min() - radius, 0), max(v.min() - radius, 0)
    u1, v1 = min(u.max() + radius + 1, w), min(v.max() + radius + 1, h)
    if u1 <= u0 or v1 <= v0:
        return out
    s = max(int(np.ceil(radius / _DISC_PX)), 1)
    inside = (u >= u0) & (u < u1) & (v >= v0) & (v < v1)
    buf = np.zeros((-(-(v1 - v0) // s), -(-(u1 - u0) // s)), np.uint8)
    buf[(v[inside] - v0) // s, (u[inside] - u0) // s] = 1
    k = 2 * int(np.ceil(radius / s)) + 1
    buf = cv2.dilate(buf, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    if s > 1:
        buf = np.repeat(np.repeat(buf, s, axis=0), s, axis=1)
    out[v0:v1, u0:u1] = buf[: v1 - v0, : u1 - u0].astype(bool)
    return out


def _near_colours(ref: list[np.ndarray], obs: list[np.ndarray], at: np.ndarray) -> np.ndarray:
    """[S] bool: whether each reference chromaticity (planes ref, 3 x [S]) lies within 0.1
    (L1) of the observed one of point at[i] (planes obs, 3 x [M, W]) in some pixel of its
    window (`RGBDDetector._agreement`)."""
    gap = (
        np.abs(ref[0][:, None] - obs[0][at])
        + np.abs(ref[1][:, None] - obs[1][at])
        + np.abs(ref[2][:, None] - obs[2][at])
    )
    return gap.min(axis=1) < 0.1


def _labelled(seg: Segments, labels: np.ndarray) -> np.ndarray:
    """[H, W] bool: the pixels of `seg`'s pieces with one of `labels` [k] (`np.isin` of the
    labels, by a lookup table: faster on a whole frame)."""
    chosen = np.zeros(seg.count + 1, bool)
    chosen[labels] = True
    return np.take(chosen, seg.labels)


def _region_mask(seg: Segments, region: np.ndarray | int) -> np.ndarray:
    """The mask [H, W] bool of a region: itself, or the piece of `seg` with that label (read
    from its bounding box: `seg.labels == label`, faster)."""
    if isinstance(region, np.ndarray):
        return region
    if seg.boxes is None:
        return seg.labels == region
    c0, r0, bw, bh = seg.boxes[region]
    out = np.zeros(seg.labels.shape, bool)
    box = (slice(r0, r0 + bh), slice(c0, c0 + bw))
    out[box] = seg.labels[box] == region
    return out


def _mask_pixels(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`np.nonzero(mask)` of a mask [H, W] bool, in the same order, read from its bounding
    box only (a fit's mask covers a small part of the frame)."""
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    v0, v1 = int(rows[0]), int(rows[-1]) + 1
    band = mask[v0:v1]
    cols = np.flatnonzero(band.any(axis=0))
    u0, u1 = int(cols[0]), int(cols[-1]) + 1
    v, u = np.nonzero(band[:, u0:u1])
    return v + v0, u + u0


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    return inter / max(np.count_nonzero(a | b), 1)
