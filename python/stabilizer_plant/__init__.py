"""stabilizer_plant: an external plant for stabilizer in a few lines.

    from stabilizer_plant import run_plant
    run_plant(lambda u: my_model.step(u), p=4, r=2, rate_hz=400, loop="lab")

See :func:`run_plant`, :func:`run` (for a :class:`Plant` object) and
:mod:`stabilizer_plant.protocol` (the wire types, defined once).
"""

from . import ipc
from .latency import StepLatencies
from .plant import LinearPlant, Plant, PlantError, RunSummary, Terminated, run, run_plant
from .protocol import PROTOCOL_VERSION, ProtocolError, ServiceNames

__all__ = [
    "ipc",
    "LinearPlant",
    "PROTOCOL_VERSION",
    "Plant",
    "PlantError",
    "ProtocolError",
    "RunSummary",
    "ServiceNames",
    "StepLatencies",
    "Terminated",
    "run",
    "run_plant",
]
__version__ = "0.2.0"
