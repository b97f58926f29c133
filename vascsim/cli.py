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

__all__ = ["main", "build_parser", "parse_args"]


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


def _is_negative_number_list(token: str) -> bool:
    """``-12.3,4.5,6``, ``-1e-3`` or ``-2,-3``: numbers, comma-separated, the first negative."""
    if not token.startswith("-") or token.startswith("--") or len(token) < 2:
        return False
    try:
        [float(part) for part in token.split(",")]
    except ValueError:
        return False
    return True


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--target -12.3,4.5,6`` as ``--target=-12.3,4.5,6``.

    argparse takes a token that starts with ``-`` for an option unless it is a plain negative
    number (``-5``, ``-0.5``), so a point typed with a negative first coordinate after an option
    that takes a value (``--target``, ``--root``, ``--seed``) was refused ("expected one
    argument"). Every such pair is joined here; no vascsim option is spelled like a number, so
    nothing else changes (after a flag that takes no value, argparse then names the flag).
    """
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if (tok.startswith("--") and "=" not in tok and len(tok) > 2 and i + 1 < len(argv)
                and _is_negative_number_list(argv[i + 1])):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        if tok == "--":                 # everything after it is positional, as argparse reads it
            out.extend(argv[i:])
            break
        out.append(tok)
        i += 1
    return out


def parse_args(argv=None) -> argparse.Namespace:
    """The parsed command line (``sys.argv[1:]`` when ``argv`` is None), negative points as typed."""
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    return build_parser().parse_args(_join_negative_values(argv))


def main(argv=None) -> int:
    """Entry point; returns the process exit code (tests call ``main([...])``)."""
    import os

    # headless by default: MuJoCo fixes its GL backend when first imported (set MUJOCO_GL=glfw
    # for a window)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from recon.errors import VascsimError

    args = parse_args(argv)
    if not getattr(args, "_run", None):
        build_parser().print_help(sys.stderr)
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
