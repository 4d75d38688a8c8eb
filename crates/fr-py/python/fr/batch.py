"""``python -m fr.batch --manifest JOBS.csv --out DIR [--address HOST:PORT]``: the jobs of an
``fr batch`` manifest on a Ray cluster (:func:`fr.distributed.run`). Exit code 0 when every job
ended ok or skipped, 1 when some failed, 2 for a bad manifest or arguments."""

from __future__ import annotations

import argparse
import sys

from . import BadInputError, FrError


def main(argv: "list[str] | None" = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fr.batch", description=__doc__)
    p.add_argument("--manifest", required=True, help="CSV or JSONL manifest (as fr batch)")
    p.add_argument("--out", required=True, help="output folder, on storage every node sees")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local cluster)")
    p.add_argument("--jobs", type=int, default=None, help="ignored (Ray schedules by CPUs); accepted for fr batch's command line")
    p.add_argument("--max-retries", type=int, default=3, help="retries of a task whose worker died")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    from .distributed import run

    try:
        report = run(a.manifest, a.out, address=a.address, max_retries=a.max_retries, progress=not a.quiet)
    except BadInputError as e:
        print(f"fr: error: {e}", file=sys.stderr)
        return 2
    except FrError as e:
        print(f"fr: error: {e}", file=sys.stderr)
        return 1
    if not a.quiet:
        print(
            f"fr: batch of {report['jobs']} jobs on Ray in {report['total_seconds']:.1f} s: {report['ok']} ok, "
            f"{report['failed']} failed, {report['skipped']} skipped ({report['jobs_per_minute']:.2f} jobs/min)",
            file=sys.stderr,
        )
    return 1 if report["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
