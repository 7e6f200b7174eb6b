"""The reports' Markdown: a jinja2 template of aqrr/data/ filled from one mapping of named values."""

from __future__ import annotations

from importlib import resources


def render_template(name: str, values: dict) -> str:
    """A Markdown template of aqrr/data/ filled from one mapping; a value it lacks is an error."""
    import jinja2

    env = jinja2.Environment(
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        autoescape=False,
    )
    text = resources.files("aqrr").joinpath(name).read_text()
    return env.from_string(text).render(values)
