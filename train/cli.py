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


def describers() -> argparse.ArgumentParser:
    """``--model`` and ``--weights-dir``: where the evaluated descriptors' weights come from."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--model", help="ONNX model for mrdesc (default: the shipped one)")
    p.add_argument("--weights-dir", help="folder with tfeat-liberty.params and hardtfeat.pth")
    return p


def overwrite() -> argparse.ArgumentParser:
    """``--overwrite``: replace existing outputs (never an input)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs (refused otherwise)")
    return p


def seed() -> argparse.ArgumentParser:
    """``--seed``: what fixes every random choice of a command."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--seed", type=int, default=0, help="fixes every random choice (default: %(default)s)")
    return p


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _argument(f: dataclasses.Field, hint: object, default: object) -> dict:
    """``add_argument`` keywords for one dataclass field: type, nargs and default from its annotation
    (``int``, ``float``, ``str``, ``X | None``, ``tuple[int, ...]`` of fixed length, ``list[str]``)."""
    options: dict = {"help": f.metadata.get("help", "")}
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # X | None: optional, default None
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        options |= {"type": args[0], "nargs": len(args)}
    elif origin is list:
        options |= {"type": args[0], "nargs": "+"}
    else:
        options["type"] = hint
    if "choices" in f.metadata:
        options["choices"] = f.metadata["choices"]
    if default is dataclasses.MISSING:
        options["required"] = True
    else:
        options["default"] = default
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
        p.add_argument(_flag(f.name), dest=prefix + f.name, metavar=f.name.upper(), **options)


def dataclass_from_arguments(cls: type, args: argparse.Namespace, prefix: str = ""):
    """The ``cls`` instance that :func:`add_dataclass_arguments`' options parsed into ``args`` describe."""
    values = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            values[f.name] = dataclass_from_arguments(hints[f.name], args, prefix + f.name + ".")
        else:
            value = getattr(args, prefix + f.name)
            values[f.name] = tuple(value) if typing.get_origin(hints[f.name]) is tuple else value
    return cls(**values)
