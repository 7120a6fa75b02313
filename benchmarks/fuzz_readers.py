"""A longer fuzz campaign over every reader (the CI test, tests/fuzz/test_fuzz_readers.py, runs 30 cases each).

    python benchmarks/fuzz_readers.py --examples 300 [--only vtk] [--out /tmp/fuzz_failures]

Prints, per target, the number of cases, how many were read, refused with an OmoteError, or failed (another
exception, a crash of the reading process, a hang: 5 s of CPU time), the slowest case and the reading process's
peak RSS.
Failing inputs are kept in --out for reproduction. Exit status 1 when anything failed.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from tests.fuzz import harness  # noqa: E402


def campaign(examples: int, only: str | None, out: Path) -> int:
    work = Path(tempfile.mkdtemp(prefix="omote_fuzz_"))
    seeds = harness.build_seeds(work / "seeds")
    worker = harness.Worker()
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(t.name, t) for t in harness.TARGETS] + [(f"structured {k}", k) for k in harness.STRUCTURED]
    failed_total = 0
    print(f"{'target':34s} {'cases':>6s} {'read':>6s} {'refused':>8s} {'failed':>7s} {'slowest s':>10s}")
    for name, job in jobs:
        if only and only not in name:
            continue
        counts: Counter = Counter()
        slowest = [0.0]

        def record(path: Path, reply: dict, started: float) -> None:
            slowest[0] = max(slowest[0], time.perf_counter() - started)
            outcome = reply["outcome"]
            counts[{"ok": "read", "omote": "refused"}.get(outcome, "failed")] += 1
            if outcome not in ("ok", "omote"):
                kept = out / f"{name.replace(' ', '_')}_{counts['failed']}_{outcome}_{path.name}"
                (shutil.copytree if path.is_dir() else shutil.copy)(path, kept)
                (out / f"{kept.name}.txt").write_text(f"{reply}\n")
                print(f"  {outcome}: {reply.get('type', '')} {reply.get('message', '')[:160]} -> {kept}")

        @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(data=st.data())
        def run(data):
            if isinstance(job, str):
                suffix, content = data.draw(harness.structured_mesh(job))
                path = work / "case" / f"case{suffix}"
                path.parent.mkdir(exist_ok=True)
                path.write_bytes(content)
                reader = "mesh"
            else:
                member = data.draw(st.sampled_from(job.members)) if job.members else ""
                content = data.draw(harness.mutated(harness.member_bytes(seeds, job, member)))
                path = harness.prepare_case(seeds, job, member, content, work / "case")
                reader = job.reader
            started = time.perf_counter()
            record(path, worker.run(reader, path), started)

        run()
        total = sum(counts.values())
        failed_total += counts["failed"]
        print(f"{name:34s} {total:6d} {counts['read']:6d} {counts['refused']:8d} {counts['failed']:7d} "
              f"{slowest[0]:10.2f}", flush=True)
    worker.stop()
    print(f"peak RSS of the reading process: {worker.peak_rss_mb:.0f} MB (address space capped at "
          f"{worker.memory_mb} MB); reader process restarts: {worker.restarts}")
    shutil.rmtree(work, ignore_errors=True)
    return 1 if failed_total else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=300, help="cases per target (default 300)")
    parser.add_argument("--only", help="only targets whose name contains this")
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "omote_fuzz_failures")
    args = parser.parse_args()
    return campaign(args.examples, args.only, args.out)


if __name__ == "__main__":
    sys.exit(main())
