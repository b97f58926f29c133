"""The ``vascsim`` command line: ``vascsim SUBCOMMAND ...``.

Each subcommand lives in its own module under :mod:`vascsim.commands` and
exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Errors that users cause (:class:`recon.errors.VascsimError`, and the file system's
``OSError``) become one line on stderr and exit code 2; anything else is a bug of ours and is
one line too (``internal error``, exit code 1), with the traceback when ``VASCSIM_DEBUG`` is set.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

__all__ = ["main", "build_parser"]


def _command_modules():
    from . import commands

    mods = []
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mods.append(importlib.import_module(f"{commands.__name__}.{info.name}"))
    return mods


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="vascsim", description=(
        "Patient scan to smooth vessel surface, simulation scenes, distance queries and guidewire runs."))
    parser.add_argument("--version", action="version", version=f"vascsim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv=None) -> int:
    """Entry point; returns the process exit code (tests call ``main([...])``)."""
    import os

    # headless by default: MuJoCo fixes its GL backend when first imported (set MUJOCO_GL=glfw
    # for a window)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from recon.errors import VascsimError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except VascsimError as e:
        print(f"vascsim {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vascsim {args.command}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"vascsim {args.command}: error: out of memory", file=sys.stderr)
        return 3
    except OSError as e:        # the file system's word (permission, disk full, ...): the user's to fix
        if os.environ.get("VASCSIM_DEBUG"):
            raise
        print(f"vascsim {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:      # a bug of ours: still one line, the traceback on request
        if os.environ.get("VASCSIM_DEBUG"):
            raise
        print(f"vascsim {args.command}: internal error: {type(e).__name__}: {e} "
              f"(set VASCSIM_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
