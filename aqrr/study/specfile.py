"""What the studies' SPEC-writing commands share: reading a YAML input and writing a SPEC for `aqrr sweep`,
with a bad input reported in one line (exit 2) and nothing written."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from aqrr.errors import ConfigError


def read_yaml(path: str | Path) -> dict:
    import yaml

    try:
        return yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"cannot read {path}: {err}") from None


def write_spec(make: Callable[[], dict], out: str | None) -> int:
    """Write the SPEC ``make()`` returns to ``out`` (stdout without one); 2 with one line on a ConfigError."""
    import yaml

    try:
        text = yaml.safe_dump(make(), sort_keys=False, allow_unicode=True)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0
