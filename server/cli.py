"""The `movin` command: one entry point, each sub-command implemented in the package it belongs to.

Each entry maps a command to ``module:function``; the function takes ``argv`` (the arguments after the
command) and returns an exit code. Modules are imported only when their command runs, so
``movin simulate`` does not pay for FastAPI and ``movin serve`` does not pay for matplotlib.
"""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("server.main", "Run the server with the virtual LiDAR playing the bundled demo clip."),
    "serve": ("server.main", "Run the live server (FastAPI + WebSockets)."),
    "simulate": ("sim.cli", "Simulate a LiDAR session from a BVH clip."),
    "calibrate": ("calibration.cli", "Calibrate ground plane and background from a session."),
    "segment": ("calibration.cli", "Segment the person in every frame of a session."),
    "dataset": ("evaluation.dataset", "Build the training cache from BVH clips."),
    "train": ("evaluation.train_cli", "Train the MOVIN model."),
    "send": ("sensors.send", "Stream a sensor or a recording to a server's ingest (docs/sensors.md)."),
    "infer": ("evaluation.infer", "Run the live tracker offline on a session, recording or source, write BVH."),
    "evaluate": ("evaluation.evaluate", "Evaluate on the test split; tables like the paper's."),
    "bench": ("evaluation.bench", "Per-stage latency percentiles of the live tracker."),
}


def _usage() -> str:
    lines = ["usage: movin COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `movin COMMAND --help` for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"movin: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    if command in ("demo", "serve", "bench"):
        # One OpenMP thread unless the user says otherwise: Open3D's clustering would otherwise
        # spread over every core and spin-wait there, taking CPU from the event loop and the other
        # sessions on exactly the small machines this server is meant for. Must precede the import.
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    module = importlib.import_module(COMMANDS[command][0])
    function = getattr(module, f"cmd_{command}")
    return int(function(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
