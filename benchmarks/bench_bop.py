"""BOP both ways, measured: export time, eval-bop's scores, and agreement with the sim's eval.

    python benchmarks/bench_bop.py [--episodes 10] [--clutter 5] [--estimators rgbd]
                                   [--export-scenes 0]

1. The eval's first --episodes scenes (--seed, --clutter, --visible; 640x480, 5 references)
   exported as a BOP dataset (`boxgrasp export-bop`), timed.
2. `eval_bop` on it with the oracle and --estimators: ADD(S)-0.1d, AR_MSSD, AR_MSPD, their
   mean and BOP 2024's MSSD AR, median ms per estimate (a table).
3. The sim's own evaluation of the same episodes (`run_episode`, no grasp): ADD(S)-0.1d per
   estimator and the share of targets whose ADD(S)-0.1d flag agrees with eval-bop's (the
   export's depth PNG rounds depth to 0.05 mm, which an estimator may feel).
   VSD's cost: eval-bop of the oracle with and without VSD, the difference per estimate.
4. Each estimator's estimates written as a BOP results file and replayed (`bop:FILE`): the
   largest pose difference and whether every record's flag is the same.
5. With --export-scenes M, the export of M more scenes (onboarding included), timed alone.
6. With --grasp-episodes G: G episodes evaluated live with grasping (oracle and
   --estimators), their estimates written as BOP results files and replayed by grasping on
   the exported scenes (`eval-bop --grasp`): pose difference, same grasp outcome and same
   ADD(S)-0.1d flag per record, grasp success live and replayed.
7. With --eval-replay-episodes E: `boxgrasp eval` of E episodes with grasping (oracle and
   --estimators, --workers processes) writing `--bop-results`, then `boxgrasp eval` of the
   same episodes with each file replayed (`--estimator bop:FILE`, in the same order, so each
   grasps with its live estimator's draws): per estimator the largest pose difference, same
   ADD(S)-0.1d flag and same grasp outcome per record, grasp success live and replayed.
   With --only-eval-replay, parts 1-6 are skipped.

Writes benchmarks/results/bench_bop.json (--tag adds a suffix).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from _cli import BadArgument, Parser, at_least, user_errors, write_run

from perception.bop.dataset import BopDataset
from perception.bop.formats import write_results
from tasks.bop.eval_bop import eval_bop, method_name, summarize, write_bop_results
from tasks.bop.export import export_bop
from tasks.bop.grasp_replay import grasp_replay
from tasks.bop.results_out import records_to_rows
from tasks.evaluation.config import EvalConfig, check_estimators
from tasks.evaluation.episode import run_episode

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clutter", type=int, default=5)
    parser.add_argument("--visible", type=float, nargs=2, default=None, metavar=("MIN", "MAX"))
    parser.add_argument("--estimators", default="rgbd")
    parser.add_argument("--export-scenes", type=int, default=0)
    parser.add_argument("--grasp-episodes", type=int, default=0)
    parser.add_argument("--eval-replay-episodes", type=int, default=0)
    parser.add_argument("--only-eval-replay", action="store_true")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    at_least(1, episodes=args.episodes, clutter=args.clutter)
    at_least(0, seed=args.seed, export_scenes=args.export_scenes,
             grasp_episodes=args.grasp_episodes,
             eval_replay_episodes=args.eval_replay_episodes)  # fmt: skip
    at_least(1, workers=args.workers)
    names = tuple(n.strip() for n in args.estimators.split(",") if n.strip())
    check_estimators(names)
    t_start = time.perf_counter()
    all_names = ("oracle", *[n for n in names if n != "oracle"])
    config = EvalConfig(
        estimators=all_names, episodes=args.episodes, seed=args.seed, clutter=args.clutter,
        visible=None if args.visible is None else tuple(args.visible), grasp=False, overlays=0,
    )  # fmt: skip
    summary: dict = {}
    if args.only_eval_replay:
        if not args.eval_replay_episodes:
            raise BadArgument("--only-eval-replay needs --eval-replay-episodes E")
        with tempfile.TemporaryDirectory(prefix="bench_bop_") as tmp:
            summary["eval_replay"] = _eval_replay_part(
                config, args.eval_replay_episodes, args.workers, Path(tmp)
            )
        _write(args, summary, t_start)
        return
    with tempfile.TemporaryDirectory(prefix="bench_bop_") as tmp:
        root = Path(tmp) / "set"
        ex = export_bop(config, root)
        summary["export"] = {"scenes": ex["scenes"], "seconds": ex["seconds"],
                             "s_per_scene": ex["seconds"] / ex["scenes"]}  # fmt: skip
        print(f"export: {ex['scenes']} scenes in {ex['seconds']:.1f} s")
        t = time.perf_counter()
        rows = eval_bop(root, all_names)
        summary["eval_bop_s"] = time.perf_counter() - t
        t = time.perf_counter()
        eval_bop(root, ["oracle"])
        t_plain = time.perf_counter() - t
        t = time.perf_counter()
        with_vsd = eval_bop(root, ["oracle"], vsd=True)
        summary["vsd_ms_per_estimate"] = 1e3 * (time.perf_counter() - t - t_plain) / len(with_vsd)
        summary["oracle_AR_VSD"] = summarize(with_vsd)["oracle"]["all"].get("AR_VSD")
        print(f"VSD: {summary['vsd_ms_per_estimate']:.1f} ms per estimate (two 640x480 renders)")
        scores = summarize(rows)
        summary["eval_bop"] = {n: s["all"] for n, s in scores.items()}
        t = time.perf_counter()
        sim = [r for i in range(config.episodes) for r in run_episode(config, i).records]
        summary["eval_sim_s"] = time.perf_counter() - t
        agree = {}
        for n in all_names:
            a = [r for r in rows if r["estimator"] == n]
            b = [r for r in sim if r["estimator"] == n]
            flags_bop = [r["adds_or_add_01d"] for r in a]
            flags_sim = [r["adds_or_add_01d"] for r in b]
            agree[n] = {
                "n": len(a),
                "adds_or_add_01d_bop": float(np.mean(flags_bop)),
                "adds_or_add_01d_sim": float(np.mean(flags_sim)),
                "flags_agree": float(np.mean([x == y for x, y in zip(flags_bop, flags_sim,
                                                                     strict=True)])),
            }  # fmt: skip
        summary["bop_vs_sim"] = agree
        replay = {}
        for p, n in zip(write_bop_results(rows, Path(tmp) / "res", ex["dataset"]), all_names,
                        strict=True):  # fmt: skip
            back = eval_bop(root, [f"bop:{p}"])
            live = [r for r in rows if r["estimator"] == n]
            d = [
                np.abs(np.subtract(x["T_cam_obj_est"], y["T_cam_obj_est"])).max()
                for x, y in zip(live, back, strict=True)
                if x["T_cam_obj_est"] is not None and y["T_cam_obj_est"] is not None
            ]
            replay[n] = {
                "max_pose_diff": float(max(d)) if d else None,
                "same_flags": all(
                    x["adds_or_add_01d"] == y["adds_or_add_01d"]
                    for x, y in zip(live, back, strict=True)
                ),  # fmt: skip
            }
        summary["replay"] = replay
        if args.export_scenes:
            big = config.with_(episodes=args.export_scenes, seed=args.seed + 1)
            ex2 = export_bop(big, Path(tmp) / "big")
            summary["export_big"] = {"scenes": ex2["scenes"], "seconds": ex2["seconds"]}
            print(f"export: {ex2['scenes']} scenes (5 refs each) in {ex2['seconds']:.1f} s")
        if args.grasp_episodes:
            summary["grasp_replay"] = _grasp_part(config, args.grasp_episodes, Path(tmp))
        if args.eval_replay_episodes:
            summary["eval_replay"] = _eval_replay_part(
                config, args.eval_replay_episodes, args.workers, Path(tmp)
            )
    heads = ("estimator", "n", "ADD(S).1d bop", "ADD(S).1d sim", "agree", "AR_MSSD", "AR_MSPD",
             "AR(2)", "AR_MSSD24", "ms")  # fmt: skip
    print("".join(f"{h:>14}" for h in heads))
    for n in all_names:
        s, g = summary["eval_bop"][n], agree[n]
        cells = (n, g["n"], g["adds_or_add_01d_bop"], g["adds_or_add_01d_sim"], g["flags_agree"],
                 s["AR_MSSD"], s["AR_MSPD"], s["AR_MSSD_MSPD"], s["AR_MSSD_bop24"],
                 s["median_ms"])  # fmt: skip
        print("".join(f"{c:>14.3f}" if isinstance(c, float) else f"{c!s:>14}" for c in cells))
    for n, r in replay.items():
        print(f"replay {n}: max pose difference {r['max_pose_diff']}, same flags {r['same_flags']}")
    _write(args, summary, t_start)


def _write(args, summary: dict, t_start: float) -> None:  # noqa: ANN001 (argparse.Namespace)
    out = RESULTS / f"bench_bop{('_' + args.tag) if args.tag else ''}.json"
    write_run(out, summary, [], args, t_start)
    print(f"wrote {out}")


def _eval_replay_part(config: EvalConfig, n: int, workers: int, tmp: Path) -> dict:
    """Step 7 of the module docstring."""
    from tasks.bop.eval_link import results_paths
    from tasks.evaluation.episode_log import read_records
    from tasks.evaluation.runner import run_eval

    live_cfg = config.with_(
        episodes=n, grasp=True, video=False, overlays=0, workers=workers,
        out=str(tmp / "live"), bop_results=str(tmp / "res"),
    )  # fmt: skip
    t = time.perf_counter()
    run_eval(live_cfg, progress=False, report=False)
    live_s = time.perf_counter() - t
    files = results_paths(live_cfg)
    names = {f"bop:{p}": e for e, p in files.items()}
    replay_cfg = live_cfg.with_(estimators=tuple(names), out=str(tmp / "replay"), bop_results=None)
    t = time.perf_counter()
    run_eval(replay_cfg, progress=False, report=False)
    replay_s = time.perf_counter() - t
    live = read_records(tmp / "live" / "episodes.jsonl")
    back = read_records(tmp / "replay" / "episodes.jsonl")
    out: dict = {"episodes": n, "workers": workers, "live_s": live_s, "replay_s": replay_s}
    for replay_name, name in names.items():
        key = lambda r: (r["episode"], r["target"])  # noqa: E731
        a = sorted((r for r in live if r["estimator"] == name), key=key)
        b = sorted((r for r in back if r["estimator"] == replay_name), key=key)
        pairs = list(zip(a, b, strict=True))
        d = [
            np.abs(np.subtract(x["T_cam_obj_est"], y["T_cam_obj_est"])).max()
            for x, y in pairs
            if x["T_cam_obj_est"] is not None and y["T_cam_obj_est"] is not None
        ]
        out[name] = {
            "n": len(pairs),
            "max_pose_diff": float(max(d)) if d else None,
            "same_failed": sum((x["T_cam_obj_est"] is None) == (y["T_cam_obj_est"] is None)
                               for x, y in pairs),
            "same_adds_flag": sum(x["adds_or_add_01d"] == y["adds_or_add_01d"] for x, y in pairs),
            "same_grasp": sum(x["grasp_success"] == y["grasp_success"] for x, y in pairs),
            "same_grasp_failure": sum(x["grasp_failure"] == y["grasp_failure"] for x, y in pairs),
            "grasp_success_live": float(np.mean([bool(x["grasp_success"]) for x, _ in pairs])),
            "grasp_success_replay": float(np.mean([bool(y["grasp_success"]) for _, y in pairs])),
            "adds_live": float(np.mean([x["adds_or_add_01d"] for x, _ in pairs])),
            "adds_replay": float(np.mean([y["adds_or_add_01d"] for _, y in pairs])),
        }  # fmt: skip
    heads = ("estimator", "n", "max pose diff", "same fail", "same ADD(S)", "same grasp",
             "same reason", "grasp live", "grasp replay", "ADD(S) live",
             "ADD(S) replay")  # fmt: skip
    print("".join(f"{h:>14}" for h in heads))
    for name in names.values():
        g = out[name]
        cells = (name, g["n"], g["max_pose_diff"], g["same_failed"], g["same_adds_flag"],
                 g["same_grasp"], g["same_grasp_failure"], g["grasp_success_live"],
                 g["grasp_success_replay"], g["adds_live"], g["adds_replay"])  # fmt: skip
        print("".join(f"{c:>14.3g}" if isinstance(c, float) else f"{c!s:>14}" for c in cells))
    print(f"live eval {live_s:.0f} s, replayed eval {replay_s:.0f} s ({workers} workers)")
    return out


def _grasp_part(config: EvalConfig, n: int, tmp: Path) -> dict:
    """Step 6 of the module docstring."""
    gcfg = config.with_(episodes=n, grasp=True, video=False)
    root = tmp / "gset"
    export_bop(gcfg.with_(grasp=False), root, onboarding=False)
    ds = BopDataset(root)
    t = time.perf_counter()
    live = [r for i in range(n) for r in run_episode(gcfg, i).records]
    live_s = time.perf_counter() - t
    rows = records_to_rows(live, ds)
    out = {"episodes": n, "live_s": live_s}
    for k, name in enumerate(gcfg.estimators):
        csv = write_results(tmp / f"{method_name(name)}_{ds.name}-test.csv", rows.get(name, []))
        t = time.perf_counter()
        back = grasp_replay(root, csv, grasp_stream=k)
        mine = [r for r in live if r["estimator"] == name]
        d = [
            np.abs(np.subtract(a["T_cam_obj_est"], b["T_cam_obj_est"])).max()
            for a, b in zip(mine, back, strict=True)
            if a["T_cam_obj_est"] is not None and b["T_cam_obj_est"] is not None
        ]
        out[name] = {
            "n": len(mine),
            "replay_s": time.perf_counter() - t,
            "max_pose_diff": float(max(d)) if d else None,
            "same_grasp": sum(a["grasp_success"] == b["grasp_success"]
                              for a, b in zip(mine, back, strict=True)),
            "same_adds_flag": sum(a["adds_or_add_01d"] == b["adds_or_add_01d"]
                                  for a, b in zip(mine, back, strict=True)),
            "grasp_success_live": float(np.mean([bool(a["grasp_success"]) for a in mine])),
            "grasp_success_replay": float(np.mean([bool(b["grasp_success"]) for b in back])),
        }  # fmt: skip
        g = out[name]
        print(
            f"grasp replay {name}: {g['n']} targets, same grasp {g['same_grasp']}, same "
            f"ADD(S) flag {g['same_adds_flag']}, success live {g['grasp_success_live']:.3f} "
            f"replayed {g['grasp_success_replay']:.3f}, max pose difference {g['max_pose_diff']}"
        )
    return out


if __name__ == "__main__":
    with user_errors():
        main()
