"""Re-exports ``speechact.errors`` (the error types moved to the root package, where the bus
layer and the model both import them from); this module name keeps working."""

from speechact.errors import InputError, NotBuiltError, reject_unknown_keys

__all__ = ["InputError", "NotBuiltError", "reject_unknown_keys"]
