"""The plant: the kinematic bicycle, HUGSIM's iLQR tracker and the controller-burden measures."""

from . import bicycle as bicycle
from . import burden as burden
from . import ilqr as ilqr
from .bicycle import WHEELBASE as WHEELBASE
from .burden import Burden as Burden
from .burden import controller_burden as controller_burden
from .ilqr import IlqrConfig as IlqrConfig
from .ilqr import IlqrParams as IlqrParams
from .ilqr import IlqrResult as IlqrResult
from .ilqr import track as track

__all__ = [
    "WHEELBASE",
    "Burden",
    "IlqrConfig",
    "IlqrParams",
    "IlqrResult",
    "bicycle",
    "burden",
    "controller_burden",
    "ilqr",
    "track",
]
