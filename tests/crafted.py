"""Files crafted to attack the tools: a torch file whose unpickling would run code."""

from pathlib import Path

import torch


class _RunsCode:
    """Unpickled with ``weights_only=False``, this runs ``exec`` and writes the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('code ran')",)


def crafted_torch_file(path: Path, marker: Path, wrap: str | None = None, **entries) -> Path:
    """Save a torch file at ``path`` that writes ``marker`` when loaded unsafely; the payload sits under
    ``wrap`` (e.g. ``"model"``, ``"state_dict"``) beside ``entries``, or is the whole file when None."""
    payload = _RunsCode(marker)
    torch.save({**entries, wrap: payload} if wrap else payload, path)
    return path
