"""The models of the front, by the name a scenario gives in ``model = "..."``.

Each is a :class:`ehpy.models.base.Model`; the rest of the package asks the scenario's model
(``Scenario.model_impl``) instead of testing the name. A new model is one module and one line here.
"""

from __future__ import annotations

from ..errors import ScenarioError
from .base import Model
from .circuit import CIRCUIT
from .network import NETWORK
from .servo import ServoModel

__all__ = ["MODELS", "Model", "get"]

# the order is the one error messages list them in
MODELS: dict[str, Model] = {"servo": ServoModel("servo"), "circuit": CIRCUIT, "pump-fed": ServoModel("pump-fed"),
                           "network": NETWORK}


def get(name: str, source: str = "") -> Model:
    """The model named ``name`` (raises :class:`ehpy.ScenarioError` naming the allowed ones)."""
    try:
        return MODELS[name]
    except (KeyError, TypeError):
        raise ScenarioError(source, "model", name, "must be one of " + ", ".join(f'"{m}"' for m in MODELS)) from None
