"""The ``data`` subcommand: ``data info FILE.h5`` prints and validates a data set;
``data merge A.h5 B.h5 ... --out C.h5`` concatenates collections of one scene.

``info`` exits 0 when the file is a complete, valid data set; 1 (with the reason on stderr)
when it is missing, incomplete, truncated or malformed. ``merge`` exits 1 with the reason when
a source is unreadable or does not match the others (see :mod:`wmvae.data.merge`).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from wmvae.data.dataset import ACTION_DIM, DatasetError, open_dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``data``."""
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION")
    sub.required = True
    info = sub.add_parser("info", help="print a data set's layout and check it (reads every chunk unless --no-hash)")
    info.add_argument("file", help="the HDF5 data set")
    info.add_argument("--no-hash", action="store_true", help="skip the content hash (and the full read it needs)")
    info.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    merge = sub.add_parser("merge", help="one data set from several collections of the same scene (resumable)")
    merge.add_argument("files", nargs="+", help="the HDF5 data sets, in the order their episodes are copied")
    merge.add_argument("--out", required=True, help="the merged data set to write")
    merge.add_argument("--no-progress", action="store_true", help="no progress bar")


def _info(args: argparse.Namespace) -> int:
    try:
        with open_dataset(args.file) as ds:
            acts = ds.actions
            parts = ds.particles
            report = {
                "file": str(ds.path),
                "size_bytes": ds.path.stat().st_size,
                "scene": ds.scene,
                "schema_version": ds.schema_version,
                "episodes": ds.num_episodes,
                "frames": ds.num_frames,
                "image_size": list(ds.image_shape),
                "particles": ds.num_particles,
                "action_low": ds.action_low.tolist(),
                "action_high": ds.action_high.tolist(),
                "actions_min": acts.reshape(-1, ACTION_DIM).min(axis=0).tolist() if acts.size else [],
                "actions_max": acts.reshape(-1, ACTION_DIM).max(axis=0).tolist() if acts.size else [],
                "seeds": [int(ds.seeds[0]), int(ds.seeds[-1])],
                "params": ds.params,
            }
            problems = []
            if not (np.all(np.isfinite(acts)) and np.all(np.isfinite(parts))):
                problems.append("non-finite actions or particles")
            elif acts.size and (np.any(acts < ds.action_low - 1e-6) or np.any(acts > ds.action_high + 1e-6)):
                problems.append("actions outside [action_low, action_high]")
            if not args.no_hash:
                report["content_sha256"] = ds.content_sha256()  # reads every image chunk
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a chunk that fails to read: truncated or corrupt
        print(f"error: {args.file} could not be read in full (truncated or corrupt?): {exc}", file=sys.stderr)
        return 1
    report["valid"] = not problems
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        h, w = report["image_size"]
        print(f"file           {report['file']} ({report['size_bytes'] / 1e6:.1f} MB)")
        print(f"scene          {report['scene']} (schema {report['schema_version']})")
        print(f"episodes       {report['episodes']} x {report['frames']} frames, images {h}x{w}, {report['particles']} particles")
        print(f"action bounds  low {_fmt(report['action_low'])} high {_fmt(report['action_high'])}")
        if report["actions_min"]:
            print(f"actions seen   min {_fmt(report['actions_min'])} max {_fmt(report['actions_max'])}")
        print(f"seeds          {report['seeds'][0]} ... {report['seeds'][1]}")
        print(f"params         {json.dumps(report['params'], sort_keys=True)}")
        if "content_sha256" in report:
            print(f"content sha256 {report['content_sha256']}")
        print("valid          " + ("yes" if not problems else "NO: " + "; ".join(problems)))
    return 0 if not problems else 1


def _merge(args: argparse.Namespace) -> int:
    from wmvae.data.merge import merge_data_sets

    try:
        path = merge_data_sets(args.files, args.out, progress=not args.no_progress)
    except (DatasetError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    with open_dataset(path) as ds:
        print(f"{path}: {ds.num_episodes} episodes x {ds.num_frames} frames from {len(args.files)} data sets")
    return 0


def _fmt(values: list) -> str:
    return "[" + ", ".join(f"{v:+.3f}" for v in values) + "]"


def run(args: argparse.Namespace) -> int:
    """Run ``data``; returns the exit status."""
    if args.data_command == "info":
        return _info(args)
    if args.data_command == "merge":
        return _merge(args)
    raise ValueError(f"unknown data action {args.data_command!r}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m wmvae.data.cli", description="inspect and validate a data set")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
