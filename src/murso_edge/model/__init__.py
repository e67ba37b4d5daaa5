"""The Mobile-URSONet model, its orientation encoding and its checkpoint format."""

from murso_edge.model.orientation import OrientationBins
from murso_edge.model.ursonet import VARIANTS, MobileURSONet, ModelConfig, count_parameters

__all__ = ["VARIANTS", "ModelConfig", "MobileURSONet", "OrientationBins", "count_parameters"]
