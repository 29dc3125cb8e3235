"""Log a class's method calls in order, arguments copied (tests that replay a real run's shield calls)."""
import numpy as np


def logged(cls, name: str, calls: list, instances: list):
    """A stand-in for ``cls.name`` that appends (name, args, kwargs) to ``calls`` and the instance to
    ``instances``, then calls the original."""
    original = getattr(cls, name)

    def call(self, *args, **kwargs):
        instances.append(self)
        calls.append((name, tuple(np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in args), dict(kwargs)))
        return original(self, *args, **kwargs)
    return call
