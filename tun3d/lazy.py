"""Lazy package exports: a package names ``{attribute: module}`` and imports a module only when one
of its names is first used (so ``import tun3d.io`` does not pull in trimesh or OpenCV)."""
from importlib import import_module


def lazy_getattr(package: str, exports: dict):
    """A module-level ``__getattr__`` for ``package`` resolving ``exports[name]`` on first use."""
    def __getattr__(name):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(import_module(module), name)
    return __getattr__
