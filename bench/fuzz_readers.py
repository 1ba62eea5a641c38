"""Long fuzz of the package readers: mutated manifests, zips, folders, EXRs and Bonn files.

Each target's inputs are mutations (tests/fuzz_targets.py: byte edits, JSON- and zip-aware
edits, EXR header edits) of seeds and of earlier inputs that reached a new reader outcome.
A reader may only refuse with TvbtfError; anything else is a crash, running past the time
limit a hang, and memory beyond the budget an allocation finding. Findings are saved under
--findings for reproduction (`fuzz_targets.CHECKS[target](open(f, "rb").read())`), and the
exit status is 1 when there are any. Targets run in a worker process each, so that a hard
crash or a hang inside C code is recorded too, and the worker restarted past that input.

    python bench/fuzz_readers.py [--inputs N] [--quick] [--seed S] [--json] [--findings DIR]
"""

from __future__ import annotations

import argparse
import faulthandler
import hashlib
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))
sys.path.insert(0, str(ROOT / "tests"))

MAX_CORPUS = 2000
# Inputs kept for further mutation stay small: grown inputs would slow every later one down
# (and their copies would count as the reader's memory).
MAX_CORPUS_INPUT = 64 * 2**10
MAX_SAVED_PER_SIGNATURE = 3
MAX_RESTARTS = 50
HARNESS_ERROR = 3  # a worker's exit status when the fuzzer itself failed (not a reader finding)
STATE_EVERY_S = 2.0


def _save_finding(finding, folder: Path, saved: Counter) -> str | None:
    saved[finding.signature] += 1
    if saved[finding.signature] > MAX_SAVED_PER_SIGNATURE:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{finding.target}-{finding.kind}-{hashlib.sha1(finding.data).hexdigest()[:12]}"
    (folder / f"{stem}.bin").write_bytes(finding.data)
    (folder / f"{stem}.txt").write_text(finding.report() + "\n", encoding="utf-8")
    return f"{stem}.bin"


def worker(args) -> None:
    """Fuzz one target in this process; progress and findings go to the --state file."""
    import fuzz_targets as fz

    target, findings_dir = args.worker, Path(args.findings)
    seeds = list(fz.seeds()[target])
    corpus = list(seeds)
    rng = random.Random(f"{args.seed}:{target}:{args.salt}")
    guard = fz.Guard(args.time_limit, args.memory_mb)
    log = fz.Log()
    outcomes, keys, saved = Counter(), set(), Counter()
    findings = []
    inflight = os.open(args.inflight, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    t0 = last_state = time.perf_counter()

    def write_state(done: int, finished: bool) -> None:
        state = {"target": target, "done": done, "finished": finished, "seconds": time.perf_counter() - t0,
                 "outcomes": dict(outcomes), "distinct_outcomes": len(keys), "mutations": dict(log.total),
                 "findings": findings, "max_rss_growth_mb": guard.max_rss_growth / 2**20,
                 "max_input_seconds": guard.max_seconds, "corpus": len(corpus)}
        tmp = args.state + ".tmp"
        Path(tmp).write_text(json.dumps(state))
        os.replace(tmp, args.state)

    for i in range(args.count):
        log.start()
        base = rng.choice(seeds) if rng.random() < 0.5 else rng.choice(corpus)
        try:
            data = fz.mutate(target, base, rng, corpus, log)
        except Exception:  # noqa: BLE001 - a bug in the mutators, not in a reader: stop loudly
            import traceback

            traceback.print_exc()
            sys.exit(HARNESS_ERROR)
        os.pwrite(inflight, data, 0)
        os.ftruncate(inflight, len(data))
        # last resort for a hang inside C code, where SIGALRM's handler cannot run: dump and exit
        faulthandler.dump_traceback_later(args.time_limit * 5 + 5, exit=True)
        outcome, finding = guard.run(target, data)
        faulthandler.cancel_dump_traceback_later()
        kind = outcome.split(":", 1)[0]
        outcomes[kind] += 1
        if finding is not None:
            findings.append({"kind": finding.kind, "signature": finding.signature, "error": finding.error,
                             "where": finding.where, "mutations": list(log.current),
                             "file": _save_finding(finding, findings_dir, saved)})
            write_state(i + 1, False)
        else:
            key = fz.outcome_key(outcome)
            if key not in keys and len(data) <= MAX_CORPUS_INPUT:  # a new reader path: mutate it further
                keys.add(key)
                if len(corpus) < MAX_CORPUS:
                    corpus.append(data)
                else:
                    corpus[rng.randrange(len(seeds), MAX_CORPUS)] = data
        if time.perf_counter() - last_state > STATE_EVERY_S:
            write_state(i + 1, False)
            last_state = time.perf_counter()
    write_state(args.count, True)


def supervise(target: str, count: int, args, tmp: Path, findings_dir: Path) -> dict:
    """Run `count` inputs of `target` in worker processes, restarting past an input that
    kills the worker (a signal, or the C-level hang watchdog)."""
    done, restarts, total = 0, 0, {"outcomes": Counter(), "mutations": Counter(), "findings": [], "seconds": 0.0,
                                  "distinct_outcomes": 0, "max_rss_growth_mb": 0.0, "max_input_seconds": 0.0}
    while done < count:
        state_path, inflight = tmp / f"{target}.state.json", tmp / f"{target}.inflight"
        log_path = tmp / f"{target}.{restarts}.log"
        state_path.unlink(missing_ok=True)
        cmd = [sys.executable, __file__, "--worker", target, "--count", str(count - done), "--seed", str(args.seed),
               "--salt", str(restarts), "--state", str(state_path), "--inflight", str(inflight),
               "--findings", str(findings_dir), "--time-limit", str(args.time_limit),
               "--memory-mb", str(args.memory_mb)]
        with open(log_path, "wb") as log:  # OpenEXR prints a warning for most bad images: keep them out of the report
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
        state = json.loads(state_path.read_text()) if state_path.exists() else {"done": 0, "finished": False}
        for key in ("outcomes", "mutations"):
            total[key].update(state.get(key, {}))
        total["findings"] += state.get("findings", [])
        total["seconds"] += state.get("seconds", 0.0)
        total["distinct_outcomes"] = max(total["distinct_outcomes"], state.get("distinct_outcomes", 0))
        total["max_rss_growth_mb"] = max(total["max_rss_growth_mb"], state.get("max_rss_growth_mb", 0.0))
        total["max_input_seconds"] = max(total["max_input_seconds"], state.get("max_input_seconds", 0.0))
        if rc == 0 and state.get("finished"):
            done = count
            break
        if rc == HARNESS_ERROR:
            sys.exit(f"{target}: the fuzzer's mutators failed (not a reader finding):\n"
                     f"{log_path.read_text(errors='replace')[-3000:]}")
        # the worker died on the input in flight (states lag by up to STATE_EVERY_S: those inputs run again)
        text = log_path.read_text(errors="replace")
        kind = "hang" if "Timeout (" in text else "crash"
        data = inflight.read_bytes() if inflight.exists() else b""
        findings_dir.mkdir(parents=True, exist_ok=True)
        stem = f"{target}-{kind}-{hashlib.sha1(data).hexdigest()[:12]}"
        (findings_dir / f"{stem}.bin").write_bytes(data)
        (findings_dir / f"{stem}.txt").write_text(f"worker exited with status {rc}\n{text[-4000:]}\n", encoding="utf-8")
        total["findings"].append({"kind": kind, "signature": f"{target}:{kind}:worker-exit-{rc}", "error":
                                  f"worker exited with status {rc}", "where": "?", "file": f"{stem}.bin"})
        total["outcomes"][kind] += 1
        done += state.get("done", 0) + 1
        restarts += 1
        if restarts > MAX_RESTARTS:
            print(f"{target}: more than {MAX_RESTARTS} worker deaths, giving up", file=sys.stderr)
            break
    total["inputs"] = done
    total["restarts"] = restarts
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=100_000, help="mutated inputs in all, split over the targets")
    ap.add_argument("--quick", action="store_true", help="3000 inputs, under a minute")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--findings", default="out/fuzz-findings", help="folder for failing inputs (default %(default)s)")
    ap.add_argument("--targets", default=None, help="comma-separated subset of manifest,zip,folder,exr,bonn")
    ap.add_argument("--time-limit", type=float, default=2.0, help="seconds one input may take (default 2)")
    ap.add_argument("--memory-mb", type=int, default=1024, help="memory one input may add (default 1024 MiB)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--salt", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--state", help=argparse.SUPPRESS)
    ap.add_argument("--inflight", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return

    import fuzz_targets as fz

    targets = args.targets.split(",") if args.targets else list(fz.TARGETS)
    unknown = sorted(set(targets) - set(fz.TARGETS))
    if unknown:
        ap.error(f"unknown target {unknown[0]!r}; choose from {', '.join(fz.TARGETS)}")
    n = 3000 if args.quick else args.inputs
    counts = {t: n // len(targets) + (i < n % len(targets)) for i, t in enumerate(targets)}
    findings_dir = Path(args.findings).resolve()
    t0 = time.perf_counter()
    per_target = {}
    with tempfile.TemporaryDirectory(prefix="tvbtf-fuzz-run-") as tmp:
        for target in targets:
            per_target[target] = supervise(target, counts[target], args, Path(tmp), findings_dir)
            if not args.json:
                r = per_target[target]
                print(f"{target:9s} {r['inputs']:7d} inputs  {r['seconds']:7.1f} s  "
                      f"{r['inputs'] / max(r['seconds'], 1e-9):6.0f}/s  findings {len(r['findings'])}", flush=True)
    seconds = time.perf_counter() - t0
    total = sum(r["inputs"] for r in per_target.values())
    kinds = Counter(f["kind"] for r in per_target.values() for f in r["findings"])
    distinct = sorted({f["signature"] for r in per_target.values() for f in r["findings"]})
    mutations = Counter()
    for r in per_target.values():
        mutations.update(r["mutations"])
    result = {
        "engine": "mutational loop (tests/fuzz_targets.py)",
        "seed": args.seed,
        "inputs": {t: r["inputs"] for t, r in per_target.items()},
        "total_inputs": total,
        "seconds": round(seconds, 1),
        "inputs_per_s": round(total / seconds, 1),
        "findings": {k: kinds.get(k, 0) for k in ("crash", "hang", "allocation", "message")},
        "distinct_findings": distinct,
        "max_rss_growth_mb": round(max(r["max_rss_growth_mb"] for r in per_target.values()), 1),
        "max_input_seconds": round(max(r["max_input_seconds"] for r in per_target.values()), 3),
        "time_limit_s": args.time_limit,
        "memory_limit_mb": args.memory_mb,
        "per_target": {t: {"inputs": r["inputs"], "seconds": round(r["seconds"], 1),
                           "inputs_per_s": round(r["inputs"] / max(r["seconds"], 1e-9), 1),
                           "outcomes": dict(r["outcomes"]), "distinct_outcomes": r["distinct_outcomes"],
                           "max_input_seconds": round(r["max_input_seconds"], 3),
                           "max_rss_growth_mb": round(r["max_rss_growth_mb"], 1), "findings": len(r["findings"]),
                           "worker_restarts": r["restarts"]} for t, r in per_target.items()},
        "mutations": dict(mutations.most_common()),
        "findings_dir": str(findings_dir) if distinct else None,
    }
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{total} inputs in {seconds:.0f} s ({result['inputs_per_s']:.0f}/s); findings: "
              + ", ".join(f"{k} {v}" for k, v in result["findings"].items()))
        for sig in distinct:
            print(f"  {sig}")
        if distinct:
            print(f"failing inputs in {findings_dir}")
    sys.exit(1 if distinct else 0)


if __name__ == "__main__":
    main()
