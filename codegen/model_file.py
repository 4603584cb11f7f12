"""A model file, plain or naming a URDF, read into a validated `ModelSpec`: codegen.spec's schema and checks for
both, codegen.urdf's import for the second (so that neither of those two modules imports the other)."""

from __future__ import annotations

from pathlib import Path

from spacecl.codegen.schema import read_toml
from spacecl.codegen.spec import ModelSpec, model_from_dict
from spacecl.codegen.urdf import model_data
from spacecl.errors import ModelError


def load_model(path: str | Path) -> ModelSpec:
    """Read and validate a model file; raises ModelError naming the file, body and field. A file naming a `urdf`
    has its bodies made from the URDF (codegen.urdf) and then the same checks."""
    data = read_toml(path, ModelError, "model")
    if "urdf" not in data:
        return model_from_dict(data, where=str(path))
    return model_from_dict(model_data(data, Path(path)), where=f"{path} (bodies made from {data['urdf']})")
