"""``python -m weights_tools <command> ...``: dispatches to ``weights_tools.<module>:main(argv)``."""
from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "train": "weights_tools.train",
    "export": "weights_tools.export",
    "dataset": "weights_tools.dataset_cli",
    "preview": "weights_tools.preview",
    "evaluate": "weights_tools.evaluate",
    "figures": "weights_tools.figures",
    "decoder-read": "weights_tools.decoder_read",
    "reroll-check": "weights_tools.reroll_check",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print("usage: python -m weights_tools {" + ",".join(COMMANDS) + "} [args...]")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    name = COMMANDS[argv[0]]
    try:
        mod = importlib.import_module(name)  # lazily: one command's deps don't block others
    except ModuleNotFoundError as e:
        if e.name == name:
            print(f"'{argv[0]}' is not available yet: module {name} does not exist")
            return 2
        raise
    return int(mod.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
