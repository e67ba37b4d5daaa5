"""murso-edge: compress a trained Mobile-URSONet for Zynq-class onboard computers."""

from murso_edge.model import MobileURSONet

__version__ = "0.1.0"
__all__ = ["MobileURSONet", "__version__"]
