"""``python -m preditor3d.batch JOBS.jsonl --out DIR …``: the ``batch`` command on its own (the same as
``preditor3d batch``), with the command's one-line errors and exit codes."""

from __future__ import annotations

import sys

from .. import cli  # first: installs the signal handlers


def main(argv: list[str] | None = None) -> int:
    from . import add_batch_parser, run_batch

    parser = cli.OneLineParser(prog="preditor3d")
    add_batch_parser(parser.add_subparsers(dest="command", parser_class=cli.OneLineParser))
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(["batch", *argv])
    debug = getattr(args, "debug", False)
    cli._quiet_loaders(debug)  # noqa: SLF001 - the same quiet loaders as every command
    try:
        return run_batch(args)
    except KeyboardInterrupt:
        from .._signals import interrupted_by
        import signal

        print("preditor3d: interrupted", file=sys.stderr)
        return 143 if interrupted_by() == signal.SIGTERM else 130
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - one line, as every command
        if debug:
            import traceback

            traceback.print_exc()
        if isinstance(exc, cli._user_error_types()):  # noqa: SLF001
            print(f"preditor3d: error: {cli._first_line(exc)}", file=sys.stderr)  # noqa: SLF001
            return cli.EXIT_USAGE
        print(f"preditor3d: internal error: {type(exc).__name__}: {cli._first_line(exc)}", file=sys.stderr)  # noqa: SLF001
        return cli.EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
