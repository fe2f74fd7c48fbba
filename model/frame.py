"""Re-exports ``speechact.frame`` (``MotionFrame`` moved to the root package, where the engine,
the sinks and the bus layer all import it from); this module name keeps working."""

from speechact.frame import VISEME_NAMES, MotionFrame

__all__ = ["VISEME_NAMES", "MotionFrame"]
