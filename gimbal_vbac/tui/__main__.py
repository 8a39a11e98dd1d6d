"""``python -m gimbal_vbac.tui``: the ``tui`` subcommand without the rest of the CLI.

``run --tui`` and ``sim --realtime --tui`` start the UI this way. Its first frame is drawn
before anything heavy is imported (Textual alone takes ~1 s to import on a loaded 2-core
machine, more on the board): a "starting…" screen written straight to the terminal, which
Textual then replaces with the live screen (docs/ui.md, "The terminal belongs to the UI").
"""

import sys

from .splash import splash


def main(argv=None) -> int:
    if "-h" not in sys.argv and "--help" not in sys.argv:
        splash()
    import argparse

    from . import _cmd_tui, add_arguments
    p = argparse.ArgumentParser(prog="gimbal-vbac tui",
                                description="Touchscreen UI attached to a running controller.")
    add_arguments(p)
    return _cmd_tui(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
