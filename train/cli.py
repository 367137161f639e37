"""Command-line pieces shared by the commands of ``python -m train``: the flags several commands take,
declared once as parent parsers, and options generated from a dataclass's fields.

A leaf module (argparse and dataclasses only), so every command module can use it.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing


def support(default: float | None = None, unset: str = "the model's") -> argparse.ArgumentParser:
    """``--support``: the patch side in units of ``kp.size`` (``default`` None: ``unset``)."""
    p = argparse.ArgumentParser(add_help=False)
    shown = f"default: {unset}" if default is None else "default: %(default)s"
    p.add_argument("--support", type=float, default=default, help=f"patch side in units of kp.size ({shown})")
    return p


def max_anisotropy(default: float | None = None, unset: str = "the model's") -> argparse.ArgumentParser:
    """``--max-anisotropy``: the affine shape normalisation cap of the patches (``default`` None: ``unset``)."""
    p = argparse.ArgumentParser(add_help=False)
    shown = f"default: {unset}" if default is None else "default: %(default)s"
    p.add_argument(
        "--max-anisotropy", type=float, default=default, help=f"affine shape cap, 1 = square regions ({shown})"
    )
    return p


def shape_iterations(
    default: int | None = None,
    unset: str = "the model's",
    what: str = "Baumberg iterations of the affine shape estimate",
) -> argparse.ArgumentParser:
    """``--shape-iterations``: ``what`` the count is (``default`` None: ``unset``)."""
    p = argparse.ArgumentParser(add_help=False)
    shown = f"default: {unset}" if default is None else "default: %(default)s"
    p.add_argument("--shape-iterations", type=int, default=default, help=f"{what} ({shown})")
    return p


def describers(refiner: bool = True) -> argparse.ArgumentParser:
    """``--model``, ``--refiner`` (where keypoints are described: ``refiner``) and ``--weights-dir``: where the
    evaluated descriptors' weights come from."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--model", help="ONNX model for mrdesc (default: the shipped one)")
    if refiner:
        p.add_argument("--refiner", help="ONNX geometry refiner for mrdesc-refined (default: the shipped one)")
    p.add_argument("--weights-dir", help="folder with tfeat-liberty.params and hardtfeat.pth")
    return p


def overwrite() -> argparse.ArgumentParser:
    """``--overwrite``: replace existing outputs (never an input)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs (refused otherwise)")
    return p


def seed(default: int = 0) -> argparse.ArgumentParser:
    """``--seed``: what fixes every random choice of a command."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--seed", type=int, default=default, help="fixes every random choice (default: %(default)s)")
    return p


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


_SCALARS = (int, float, str)


def _optional(hint: object) -> tuple[object, bool]:
    """``(X, True)`` for ``X | None`` (``Optional[X]``), ``(hint, False)`` otherwise."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0], True
    return hint, False


def _unsupported(f: dataclasses.Field, hint: object) -> TypeError:
    return TypeError(
        f"field {f.name!r}: annotation {hint!r} has no command-line form (int, float, str, bool, "
        "X | None, tuple[X, ...], tuple[X, X], list[X] of int, float or str)"
    )


def _argument(f: dataclasses.Field, hint: object, default: object) -> dict:
    """``add_argument`` keywords for one dataclass field: type, nargs and default from its annotation
    (``int``, ``float``, ``str``, ``bool`` (``--flag``/``--no-flag``), ``X | None``, ``tuple[X, ...]`` of any
    length, ``tuple[X, X]`` of fixed length, ``list[X]``).

    Raises:
        TypeError: an annotation with no command-line form (the message names the field).
    """
    options: dict = {"help": f.metadata.get("help", "")}
    hint, _ = _optional(hint)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is bool:
        options["action"] = argparse.BooleanOptionalAction
    elif origin is tuple and len(args) == 2 and args[1] is Ellipsis and args[0] in _SCALARS:
        options |= {"type": args[0], "nargs": "+"}
    elif origin is tuple and args and Ellipsis not in args and len(set(args)) == 1 and args[0] in _SCALARS:
        options |= {"type": args[0], "nargs": len(args)}
    elif origin is list and len(args) == 1 and args[0] in _SCALARS:
        options |= {"type": args[0], "nargs": "+"}
    elif hint in _SCALARS:
        options["type"] = hint
    else:
        raise _unsupported(f, hint)
    if "choices" in f.metadata:
        options["choices"] = f.metadata["choices"]
        options["help"] += f" (one of: {', '.join(map(str, f.metadata['choices']))})"
    if default is dataclasses.MISSING:
        options["required"] = True
    else:
        options["default"] = default
        if "default" not in options["help"]:  # unless the help says what the default means
            options["help"] += " (default: %(default)s)"
    return options


def add_dataclass_arguments(p: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
    """One option per field of dataclass ``cls`` (``snake_case`` -> ``--snake-case``), recursing into fields
    that are dataclasses themselves (their options are named by their own fields). Help and choices come
    from ``field(metadata={"help": ..., "choices": ...})``; a field without a default is required."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            add_dataclass_arguments(p, hints[f.name], prefix + f.name + ".")
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        options = _argument(f, hints[f.name], default)
        if options.get("action") is not argparse.BooleanOptionalAction:
            options["metavar"] = f.name.upper()
        action = p.add_argument(_flag(f.name), dest=prefix + f.name, **options)
        suffix = " (default: %(default)s)"
        action.help = action.help.replace(suffix + suffix, suffix)  # BooleanOptionalAction's own, before 3.13


def dataclass_from_arguments(cls: type, args: argparse.Namespace, prefix: str = ""):
    """The ``cls`` instance that :func:`add_dataclass_arguments`' options parsed into ``args`` describe."""
    values = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            values[f.name] = dataclass_from_arguments(hints[f.name], args, prefix + f.name + ".")
        else:
            value = getattr(args, prefix + f.name)
            is_tuple = typing.get_origin(_optional(hints[f.name])[0]) is tuple
            values[f.name] = tuple(value) if is_tuple and value is not None else value
    return cls(**values)
