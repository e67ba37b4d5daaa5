"""murso-edge: compress a trained Mobile-URSONet for Zynq-class onboard computers.

Example::

    >>> import murso_edge
    >>> model = murso_edge.MobileURSONet(bins=8)         # bins=None: quaternion regression
    >>> sum(p.numel() for p in model.parameters())
    2883587
"""

from murso_edge.model import MobileURSONet
from murso_edge.model.checkpoint import load_checkpoint

__version__ = "0.1.0"
__all__ = ["MobileURSONet", "__version__", "load_checkpoint"]
