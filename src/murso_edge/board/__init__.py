"""The board side of murso-edge: what runs on the target, without torch and without murso-edge installed.

A leaf package: its modules import the standard library, numpy, onnxruntime, opencv and (only to check a
signature) ``cryptography``, never the rest of murso_edge, because ``murso-edge export`` copies
:mod:`murso_edge.board.runtime` into every bundle as ``run.py``. The toolkit imports from here (one pre-processing
function, one image decoder, one manifest format), never the other way round.
"""
