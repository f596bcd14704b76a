"""`companion` console command: one subcommand per job, each a module with `main(argv)`.

Subcommand modules are imported lazily so that `companion --help` stays fast and a broken
optional part (e.g. training without torch) never breaks the others.
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("companion.sim_cli", "closed-loop SITL demo on the built-in simulated autopilot"),
    "run": ("companion.run_cli", "run the companion against an autopilot (real or SITL)"),
    "autopilot": ("sitl.autopilot_server", "start the built-in simulated autopilot (PX4/ArduPilot flavour)"),
    "dataset": ("companion.dataset_cli", "make, import or export labelled depth frame-sets"),
    "train": ("models.train", "generate data, train and export the ONNX detector (needs the train extra)"),
    "train-verifier": ("models.train_verifier", "train and export the second-stage box verifier"),
    "quantize": ("models.quantize", "the detector network in int8 for faster CPU inference (needs onnx)"),
    "make-model": ("models.recipe", "the shipped detector from nothing: data, network, verifier"),
    "eval-detector": ("companion.eval_detector", "score a detector on a frame-set"),
    "eval-localizer": ("companion.eval_localizer", "score 3D localization on a frame-set"),
    "eval-tracker": ("companion.eval_tracker", "score the tracker on simulated multi-intruder scenarios"),
    "campaign": ("sitl.campaign", "randomised closed-loop encounter campaigns"),
    "replay": ("companion.replay", "replay a flight log through fresh stages (--diff: what changed)"),
}


def _usage() -> str:
    lines = ["usage: companion <command> [options]", "", "commands:"]
    lines += [f"  {name:<15} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"companion: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
