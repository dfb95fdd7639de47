"""Running an evaluation: checks, the output folder, resuming, dispatch, retries, outputs.

`run_eval(config)` writes into `config.out`:
- `config.json`: the configuration (a resumed run must match its result fields);
- `episodes.jsonl`: one line per (episode, target, estimator), appended as each episode ends;
- `errors.jsonl`: every episode attempt that raised or whose worker died (each is retried
  once; an episode that fails twice is recorded in `episodes.jsonl` with its error);
- `overlays/*.png`, `grasp.gif` (one grasp), `summary.json`, `report.md` and `plots/`;
- with `config.rerun`, a Rerun recording (.rrd) of the episodes run now, logged here in the
  parent as each episode returns (`tasks.evaluation.rerun_log`), whatever the backend.
Running the same command again skips the finished episodes. A run whose every episode
failed has no result: it raises TaskError with the first error and writes no summary.

One run at a time per folder: the run holds the folder's lock (`tasks.run_folder`), and a
second one refuses at once and writes nothing. A write that fails (a full disk, a read-only
filesystem) is one OutputWriteError; the episodes recorded before stay valid and the same
command resumes once the disk has room.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2

from tasks.evaluation.backends import Backend, make_backend
from tasks.evaluation.config import EvalConfig, check_estimators
from tasks.evaluation.episode import EpisodeResult, error_records, object_source
from tasks.evaluation.episode_log import EPISODES_FILE, EpisodeLog
from tasks.evaluation.run_files import (
    CONFIG_FILE,
    ERRORS_FILE,
    OVERLAY_DIR,
    REPORT_FILE,
    SUMMARY_FILE,
    VIDEO_FILE,
    load_run,
)
from tasks.evaluation.summary import summarize, write_summary
from tasks.exceptions import ConfigError, OutputWriteError, TaskError
from tasks.run_folder import RunFolderLock

__all__ = ["RunResult", "run_eval", "check_run", "output_error"]

_ATTEMPTS = 2  # an episode that fails is retried once


@dataclass(frozen=True)
class RunResult:
    """What `run_eval` did: output folder, summary, episodes run now, already done before,
    episodes recorded with an error, bytes of an incomplete tail dropped on resume."""

    out: Path
    summary: dict
    ran: int
    skipped: int
    errors: int
    dropped_bytes: int
    seconds: float


def check_run(config: EvalConfig) -> None:
    """Everything that can be checked before the first episode (raises the project's errors):
    estimator names, the object folder, grasping, the Rerun file and Ray availability."""
    check_estimators(config.estimators, config.estimator_args)
    if any(e.startswith("bop:") for e in config.estimators):
        from tasks.bop.eval_link import check_results

        check_results(config)  # a results file of other scenes is refused before any episode
    if config.objects != "procedural":
        path = Path(config.objects)
        if not path.is_dir():
            raise ConfigError(
                f"--objects {config.objects}: no such folder; give 'procedural' or a folder of "
                "objects (subfolders with a model.xml, or mesh files)"
            )
    object_source(config)  # loads the folder once: bad objects fail here, not per episode
    if config.rerun is not None:
        from tasks.evaluation.rerun_log import check_rerun_path, require_rerun

        check_rerun_path(config.rerun)
        require_rerun()
    if config.backend == "ray":
        try:
            import ray  # noqa: F401
        except ModuleNotFoundError as exc:
            raise ConfigError(
                "--backend ray needs Ray: pip install 'boxgrasp[ray]' (or use --backend local)"
            ) from exc


def _prepare_out(config: EvalConfig) -> Path:
    """Check the locked output folder and write config.json into it."""
    out = config.out_dir
    if not os.access(out, os.R_OK | os.W_OK | os.X_OK):
        raise ConfigError(
            f"the output folder {out} is not readable and writable; choose another --out"
        )
    probe = out / ".write-test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"cannot write into {out} ({exc}); choose another --out") from exc
    cfg_path = out / CONFIG_FILE
    mine = config.result_fields()
    if cfg_path.exists():
        try:
            theirs = json.loads(cfg_path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{cfg_path} is unreadable ({exc}); choose another --out") from exc
        if not isinstance(theirs, dict):
            raise ConfigError(f"{cfg_path} is not an eval configuration; choose another --out")
        # Compare the result fields (those newer than the folder at their defaults), and any
        # field this version does not know.
        theirs = EvalConfig.with_defaults(theirs)
        theirs = {k: v for k, v in theirs.items() if k in mine or k not in config.to_dict()}
        diff = sorted(k for k in set(mine) | set(theirs) if theirs.get(k) != mine.get(k))
        if diff:
            what = "; ".join(f"{k}: {theirs.get(k)!r} there, {mine.get(k)!r} now" for k in diff)
            raise ConfigError(
                f"{out} holds a run with another configuration ({what}); rerun it with the same "
                "settings to resume, or choose another --out"
            )
    elif (out / EPISODES_FILE).exists():
        raise ConfigError(f"{out} has {EPISODES_FILE} but no {CONFIG_FILE}; choose another --out")
    tmp = cfg_path.with_name(CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    os.replace(tmp, cfg_path)
    return out


def run_eval(
    config: EvalConfig,
    *,
    progress: bool = True,
    report: bool = True,
    backend: Backend | None = None,
) -> RunResult:
    """Run (or resume) the evaluation `config` describes; see the module docstring.

    backend: where episodes run (default `make_backend(config)`; closed when done).
    Holds the folder's `RunFolderLock` throughout: a second run on the same folder raises
    RunFolderInUseError and writes nothing there. A write that fails (a full disk, a read-only
    filesystem) raises OutputWriteError; the episodes recorded before stay valid.
    """
    t0 = time.perf_counter()
    with RunFolderLock(config.out_dir) as lock:  # first: a folder in use is refused at once
        check_run(config)
        if lock.taken_over and progress:
            print(f"note: took over {config.out_dir} from a run that ended without releasing it "
                  f"({lock.taken_over})", file=sys.stderr)  # fmt: skip
        try:
            return _run_locked(config, progress, report, backend, t0)
        except OSError as exc:
            raise output_error(config.out_dir, exc) from exc


def output_error(out: Path, exc: OSError) -> OutputWriteError:
    """The one-line error of a write into run folder `out` that failed (a full disk, a
    read-only filesystem): what failed, and that what was written before is intact."""
    where = f" {exc.filename}" if exc.filename else ""
    return OutputWriteError(
        f"cannot write{where} ({exc.strerror or exc}); the episodes recorded before in "
        f"{out / EPISODES_FILE} are intact: free space or make {out} writable, then run the "
        "same command to resume"
    )


def _run_locked(
    config: EvalConfig, progress: bool, report: bool, backend: Backend | None, t0: float
) -> RunResult:
    from tqdm import tqdm

    out = _prepare_out(config)
    n_errors, first_error = 0, ""
    rerun_log = None
    if config.rerun is not None:
        from tasks.evaluation.rerun_log import RerunLog

        rerun_log = RerunLog(config.rerun)
    with EpisodeLog(out / EPISODES_FILE) as log, rerun_log or contextlib.nullcontext():
        todo = [i for i in range(config.episodes) if i not in log.done]
        skipped = config.episodes - len(todo)
        bar = tqdm(
            total=config.episodes,
            initial=skipped,
            unit="episode",
            desc="eval",
            disable=not progress,
            dynamic_ncols=True,
        )

        def on_step(msg: str) -> None:
            bar.set_postfix_str(msg, refresh=True)

        attempts = dict.fromkeys(todo, 1)
        with backend or make_backend(config, on_step) as backend:
            for i in todo:
                backend.submit(i)
            while backend.pending:
                index, (status, value) = backend.next_done()
                if status == "error":
                    _log_error(out, index, attempts[index], value)
                    if attempts[index] < _ATTEMPTS:
                        attempts[index] += 1
                        backend.submit(index)
                        continue
                    log.append(error_records(config, index, value))
                    n_errors += 1
                    first_error = first_error or value.splitlines()[0]
                else:
                    _save_episode(out, config, value, log)
                    if rerun_log is not None and value.trace is not None:
                        rerun_log.log_episode(index, value.trace, value.records)
                bar.update(1)
        bar.close()
        dropped = log.dropped_bytes
    if n_errors == config.episodes:  # no result at all: say why, and write no summary
        raise TaskError(
            f"all {n_errors} episodes failed, e.g. {first_error} (each error is in "
            f"{out / ERRORS_FILE})"
        )
    summary = write_outputs(out, config, report=report)
    return RunResult(
        out=out,
        summary=summary,
        ran=len(todo),
        skipped=skipped,
        errors=n_errors,
        dropped_bytes=dropped,
        seconds=time.perf_counter() - t0,
    )


def _save_episode(out: Path, config: EvalConfig, result: EpisodeResult, log: EpisodeLog) -> None:
    if result.overlays:
        (out / OVERLAY_DIR).mkdir(exist_ok=True)
        for name, img in result.overlays.items():
            # encoded here and written by Python, so that a full disk raises (cv2.imwrite
            # returns False); a cut overlay is rewritten when its unfinished episode reruns
            ok, png = cv2.imencode(
                Path(name).suffix or ".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            )
            if not ok:
                raise TaskError(f"cannot encode overlay {name}")
            (out / OVERLAY_DIR / name).write_bytes(png.tobytes())
    if result.video and not (out / VIDEO_FILE).exists():
        from tasks.evaluation.video import write_gif

        tmp = out / f".tmp-{VIDEO_FILE}"  # renamed into place: a cut GIF is never taken as one
        write_gif(result.video, tmp)
        os.replace(tmp, out / VIDEO_FILE)
    log.append(result.records)  # last: an episode is done only once all of it is on disk


def _log_error(out: Path, index: int, attempt: int, error: str) -> None:
    line = {"episode": index, "attempt": attempt, "error": error, "time": time.time()}
    with open(out / ERRORS_FILE, "a") as f:
        f.write(json.dumps(line) + "\n")


def write_outputs(out: Path, config: EvalConfig, *, report: bool = True) -> dict:
    """summary.json (and report.md with its plots) from the run folder's records."""
    _, records = load_run(out)
    summary = summarize(records, config.to_dict(), config.estimators)
    write_summary(summary, out / SUMMARY_FILE)  # atomic: the old summary or the new one
    if config.bop_results is not None:
        from tasks.bop.eval_link import write_results

        write_results(config, records)
    if report:
        from tasks.evaluation.report import write_report

        try:
            write_report(out)
        except OSError:
            with contextlib.suppress(OSError):  # a cut report must not look like a whole one
                (out / REPORT_FILE).unlink()
            raise
    return summary
