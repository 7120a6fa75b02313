"""The default template, loaded once per process for every panel (reading and checking it takes ~0.7 s: the
start-up preload loads it in a worker, gui.app.preload). Panels must not modify it (core.template.Template)."""

from __future__ import annotations

import functools

from core.template import Template, load_template


@functools.cache
def default_template() -> Template:
    return load_template("default")
