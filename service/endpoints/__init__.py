"""Every solve endpoint, declared once, by area: the registry (:mod:`service.endpoints.registry`)
and the area modules that fill it, imported here in the order their routes and job kinds appear."""

from service.endpoints.registry import ENDPOINTS, Endpoint, Example, Inputs, Split

# isort: off
from service.endpoints import transport  # noqa: F401  (each area registers its endpoints)
from service.endpoints import control  # noqa: F401
from service.endpoints import refinement  # noqa: F401
from service.endpoints import modelling  # noqa: F401
# isort: on

__all__ = ["ENDPOINTS", "Endpoint", "Example", "Inputs", "Split"]
