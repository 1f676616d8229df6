"""Registry of the built-in power-train model definitions, by name."""
from __future__ import annotations

from . import de, fp, sp
from .modeldef import ModelDefinition

MODELS: dict[str, ModelDefinition] = {m.name: m for m in (sp.MODEL, fp.MODEL, de.MODEL)}
