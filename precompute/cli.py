"""``python -m precompute``: build and store the basis of every (or each named) LER.

``python -m precompute worker ...`` runs a build worker instead, and
``--distributed`` hands the builds to such workers
(:mod:`precompute.distributed`).

Exit status: 0 every LER built or already up to date; 1 a build failed; 2 bad
usage, configuration or store URL; 3 the store is unreachable or not
writable; 4 another run holds an LER's write lock (that LER was not built);
130 interrupted. Errors are one message on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TextIO

from precompute.kit import (
    CONFIG_ENV,
    EXIT_BUILD_FAILED,
    EXIT_INTERRUPTED,
    EXIT_LOCKED,
    EXIT_OK,
    EXIT_STORE,
    EXIT_USAGE,
    add_config_and_store,
    fail,
    positive_int,
    seconds,
    summary_line,
)


def build_parser() -> argparse.ArgumentParser:
    """Return the command line parser (docs/store.md: the precompute's flags)."""
    from precoder.store import DEFAULT_STORE_URL

    parser = argparse.ArgumentParser(
        prog="python -m precompute",
        description=(
            "Build the SVD basis of every (or each named) LER of a configuration and write it to "
            "the basis store as a new version. An LER whose stored basis already matches its "
            "configuration (same fingerprint) is skipped unless --force."
        ),
        epilog=(
            "exit status: 0 done, 1 a build failed, 2 bad usage/config/store URL, 3 store "
            "unreachable or not writable (--distributed: not Redis, or no live worker), 4 another "
            "run holds an LER's lock, 130 interrupted. 'python -m precompute worker --help': the "
            "build worker of --distributed"
        ),
    )
    add_config_and_store(
        parser,
        "the YAML configuration",
        "redis://host:port/db, file://DIR or a directory",
        f"./{DEFAULT_STORE_URL}",
    )
    parser.add_argument(
        "--ler",
        metavar="ID",
        nargs="+",
        action="extend",
        dest="ler_ids",
        help="build only these LERs (repeatable; default: every LER of the config)",
    )
    parser.add_argument(
        "--force", action="store_true", help="write a new version even if the basis is unchanged"
    )
    parser.add_argument(
        "--jobs",
        metavar="N",
        type=positive_int,
        default=1,
        help="build up to N LERs at once, in separate processes (default 1)",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="hand one build job per LER that needs one to the build workers on the Redis store "
        "(python -m precompute worker) and wait for them",
    )
    parser.add_argument(
        "--wait-for-workers",
        metavar="SECONDS",
        type=seconds,
        default=0.0,
        help="with --distributed, how long to wait for a live build worker (default 0: fail at "
        "once if none)",
    )
    parser.add_argument(
        "--method",
        choices=("randomized", "svd"),
        default="randomized",
        help="basis builder (default randomized; svd is numpy's full SVD, slower, same basis)",
    )
    return parser


def main(
    argv: Sequence[str] | None = None, stdout: TextIO | None = None, stderr: TextIO | None = None
) -> int:
    """Run the precompute command; return its exit status (see the module docstring)."""
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["worker"]:
        from precompute.distributed import worker_main

        return worker_main(argv[1:], err)
    args = build_parser().parse_args(argv)
    if not args.config:
        return fail(err, EXIT_USAGE, f"no configuration: pass --config FILE or set {CONFIG_ENV}")
    if args.distributed and args.jobs > 1:
        return fail(err, EXIT_USAGE, "--jobs builds here; --distributed hands builds to workers: "
                    "choose one")  # fmt: skip
    try:
        return _run(args, out, err)
    except KeyboardInterrupt:
        return fail(
            err, EXIT_INTERRUPTED, "interrupted; the store still serves the previous versions"
        )
    except Exception as exc:  # a bug, not a user error: still one message, with what to report
        return fail(
            err,
            EXIT_BUILD_FAILED,
            f"unexpected {type(exc).__name__}: {exc}; the store still serves the previous "
            f"versions (please report this with the command you ran)",
        )


def _run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    # Imported here so that --help and usage errors answer at once.
    from precoder.build import BuildTask, Status, run
    from precoder.config import ConfigError, load_config, resolve_lers
    from precoder.store import InvalidStoreUrl, StoreUnavailable, open_store
    from precompute.progress import make_progress

    try:
        config = load_config(args.config)
        sites = resolve_lers(config, args.ler_ids, source=repr(args.config))
    except ConfigError as exc:
        return fail(err, EXIT_USAGE, str(exc))
    try:
        store = open_store(args.store)
        store.ping()
    except InvalidStoreUrl as exc:
        return fail(err, EXIT_USAGE, str(exc))
    except StoreUnavailable as exc:
        return fail(err, EXIT_STORE, f"{exc} (nothing was built)")

    queue = None
    if args.distributed:
        from precompute.distributed import open_queue

        try:
            queue = open_queue(store, args.wait_for_workers)
        except StoreUnavailable as exc:  # not Redis, unreachable, or no live worker
            store.close()
            return fail(err, EXIT_STORE, f"{exc} (nothing was built)")

    tasks = [BuildTask.from_site(site) for site in sites.values()]
    progress = make_progress(err)
    for task in tasks:
        progress.begin(task.ler_id, task.n_elements, task.n_samples)
        for note in task.warnings:
            err.write(f"precompute: warning: {note}\n")
    try:
        if queue is not None:
            from precompute.distributed import run_distributed

            try:
                outcomes = run_distributed(
                    queue, store, tasks, force=args.force, method=args.method, progress=progress
                )
            except KeyboardInterrupt:
                return fail(err, EXIT_INTERRUPTED, "interrupted; the jobs handed out stay queued "
                            "and the workers still build them")  # fmt: skip
        else:
            outcomes = run(
                store,
                args.store,
                tasks,
                force=args.force,
                jobs=args.jobs,
                method=args.method,
                progress=progress.stage,
                on_outcome=progress.done,
            )
    except StoreUnavailable as exc:  # --distributed: Redis failed, or every worker stopped
        return fail(err, EXIT_STORE, str(exc))
    finally:
        progress.close()
        store.close()
    for outcome in outcomes:
        out.write(summary_line(outcome) + "\n")
        for note in outcome.warnings:
            err.write(f"precompute: warning: {outcome.ler_id}: {note}\n")
    out.flush()
    err.flush()
    statuses = {o.status for o in outcomes}
    code = EXIT_OK
    if Status.STORE_ERROR in statuses:
        code = EXIT_STORE
    elif Status.FAILED in statuses:
        code = EXIT_BUILD_FAILED
    elif Status.LOCKED in statuses:
        code = EXIT_LOCKED
    if code != EXIT_OK:
        # The per-LER lines above say it on stdout; stderr gets the one error line of the
        # exit-code table (what a script or an operator greps for).
        problems = [o for o in outcomes if o.status not in (Status.BUILT, Status.UNCHANGED)]
        fail(
            err,
            code,
            "; ".join(f"{o.ler_id}: {o.status.value}: {o.message}" for o in problems)
            + " (what the store served before is unchanged)",
        )
    return code
