"""``key=value`` command-line arguments for the small entry points (collect, evaluate,
behaviour, rlpd, scripted_lift): the parser and the value types they share."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Mapping, Sequence

import yaml


def parse_key_values(
    argv: Sequence[str], types: Mapping[str, Callable[[str], object]], required: Sequence[str]
) -> dict[str, object]:
    """``["k=v", ...]`` -> ``{k: types[k](v)}``; a ValueError names the bad or missing argument."""
    kwargs: dict[str, object] = {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key not in types:
            raise ValueError(f"unknown argument {arg!r} (expected key=value, keys: {list(types)})")
        try:
            kwargs[key] = types[key](value)
        except ValueError as err:
            raise ValueError(f"bad value for {key}: {err}") from err
    missing = [key for key in required if key not in kwargs]
    if missing:
        raise ValueError(
            f"missing required argument(s): {', '.join(f'{key}=<...>' for key in missing)}"
        )
    return kwargs


def parse_with_planner(
    argv: Sequence[str], types: Mapping[str, Callable[[str], object]], required: Sequence[str]
) -> dict[str, object]:
    """:func:`parse_key_values`, plus ``planner.<setting>=<value>`` arguments gathered under
    ``"planner"`` with values read as YAML (``128``, ``none``, ``true``); the config checks them."""
    planner = [arg.partition("=") for arg in argv if arg.startswith("planner.")]
    kwargs = parse_key_values(
        [arg for arg in argv if not arg.startswith("planner.")], types, required
    )
    if planner:
        kwargs["planner"] = {key: _yaml_value(value) for key, _, value in planner}
    return kwargs


def _yaml_value(text: str) -> object:
    """A YAML scalar, with ``1e-6`` a number: YAML 1.1 (PyYAML) reads it as a string, Hydra's
    grammar as a float, and the same setting must mean the same on both command lines."""
    value = yaml.safe_load(text)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    return value


def boolean(value: str) -> bool:
    """``true/false``, ``1/0``, ``yes/no`` (any case)."""
    if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(f"expected true or false, got {value!r}")
    return value.lower() in ("true", "1", "yes")


def positive_int(value: str) -> int:
    number = int(value)
    if number < 1:
        raise ValueError(f"expected a positive integer, got {value!r}")
    return number


def list_of(item: Callable[[str], object]) -> Callable[[str], list]:
    """A parser of ``[a,b,...]`` whose items ``item`` parses."""

    def parse(value: str) -> list:
        body = value.strip()
        if not (body.startswith("[") and body.endswith("]")):
            raise ValueError(f"expected a list like [1,2], got {value!r}")
        return [item(x) for x in body[1:-1].split(",") if x.strip()]

    return parse


def run_main(
    prog: str,
    argv: Sequence[str] | None,
    *,
    usage: str,
    doc: str,
    parse: Callable[[Sequence[str]], dict],
    run: Callable[[dict], str | dict],
    errors: tuple[type[Exception], ...] = (ValueError, FileNotFoundError),
) -> int:
    """A ``key=value`` entry point: ``--help`` prints ``usage`` and ``doc``; otherwise
    ``run(parse(argv))`` and its message on one line, or a summary ``dict`` as one JSON line
    for scripts to read (exit 0), or one ``<prog>: error: ...`` line (exit 2) for ``errors``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(arg in ("-h", "--help", "help") for arg in argv):
        print(f"{usage}\n\n{doc}")
        return 0
    try:
        message = run(parse(argv))
    except errors as err:
        print(f"{prog}: error: {err} (see --help)", file=sys.stderr)
        return 2
    print(json.dumps(message) if isinstance(message, dict) else f"{prog}: {message}")
    return 0


def run_checkpoint_main(
    prog: str,
    argv: Sequence[str] | None,
    *,
    usage: str,
    doc: str,
    types: Mapping[str, Callable[[str], object]],
    run: Callable[..., dict],
) -> int:
    """:func:`run_main` for a command on ``checkpoint=<path>`` that also takes
    ``planner.<setting>=<value>``: ``run(**kwargs)`` on :func:`parse_with_planner`'s result."""
    return run_main(
        prog,
        argv,
        usage=usage,
        doc=doc,
        parse=lambda args: parse_with_planner(args, types, ("checkpoint",)),
        run=lambda kwargs: run(**kwargs),
    )
