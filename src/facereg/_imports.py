"""libigl imported without the numpy submodules scipy's import touches but never uses.

libigl's extension loads ``scipy.sparse``, which loads scipy's array-API compatibility layer; that
layer copies numpy's namespace (``from numpy import *`` and a ``getattr`` of every name numpy
lists), and numpy imports its lazy submodules on such an access: ``numpy.testing`` (with
``unittest``), ``numpy.f2py``, ``numpy.random``, ``numpy.ma``, ``numpy.polynomial`` and a few
smaller ones, about 0.1 s of the 0.15-0.17 s that ``import igl`` costs a command (``register``),
for modules nothing there calls. :func:`import_igl` imports libigl with those submodules made
lazy (:class:`importlib.util.LazyLoader`): each is a module object whose code runs on the first
access to one of its attributes, by whoever makes it, so every use still finds the real module.
"""

from __future__ import annotations

import contextlib
import importlib.machinery
import importlib.util
import sys
from typing import Iterator

#: numpy's lazily imported submodules that scipy's namespace copy reaches (plain Python packages).
LAZY_NUMPY_SUBMODULES = frozenset({"numpy.testing", "numpy.f2py", "numpy.random", "numpy.ma",
                                   "numpy.polynomial", "numpy.char", "numpy.rec", "numpy.strings",
                                   "numpy.ctypeslib"})


class _LazyNumpySubmodules:
    """A meta-path finder: the specs the other finders give for those submodules, with their
    source loader wrapped in a LazyLoader (anything else is left to the other finders)."""

    def find_spec(self, name, path, target=None):
        if name not in LAZY_NUMPY_SUBMODULES:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        if type(spec.loader) is not importlib.machinery.SourceFileLoader:
            return spec   # LazyLoader needs a loader that creates no module of its own
        spec.loader = importlib.util.LazyLoader(spec.loader)
        return spec


@contextlib.contextmanager
def lazy_numpy_submodules() -> Iterator[None]:
    """Within the block, numpy's submodules in :data:`LAZY_NUMPY_SUBMODULES` import lazily."""
    finder = _LazyNumpySubmodules()
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        with contextlib.suppress(ValueError):
            sys.meta_path.remove(finder)


class _UnchangedDoc:
    """Stands in for scipy's ``FunctionDoc`` in its import-time docstring decorators: no sections
    parsed, nothing added; ``str()`` gives the object's docstring back (after the signature line
    the decorators strip)."""

    def __init__(self, obj, *args, **kwargs):
        self._doc = getattr(obj, "__doc__", None) or ""

    def __getitem__(self, section):
        return []     # a section the decorator appends its note to, or reads parameters from

    def __str__(self):
        return "\n" + self._doc


#: scipy's modules whose import-time decorators rewrite docstrings through ``FunctionDoc``.
_DOC_DECORATOR_MODULES = ("scipy._lib._util", "scipy._lib._array_api")


def prime_scipy() -> None:
    """Import ``scipy.sparse`` (and with it scipy's array-API layer, which every scipy subpackage
    loads first) with those numpy submodules lazy, for a command that will use scipy anyway.

    A command whose first scipy import is ``scipy.spatial`` (``landmark``: the pre-alignment's
    rotations, the kd-trees) would otherwise pay the namespace copy's imports there (~0.15 s CPU),
    outside :func:`import_igl`'s block; after this call they are lazy whatever imports scipy next.

    Also for the rest of the process: scipy's decorators leave the docstrings of the functions
    they wrap as written. scipy 1.15+ parses ~230 of them with its numpydoc parser while
    ``scipy.special``, ``scipy.linalg`` and ``scipy.spatial`` import, to append notes (array-API
    support, batching, ``rng``) that only ``help()`` shows: ~0.05 CPU s of ``landmark``'s imports.
    Only the CLI calls this (a command's process, where nobody reads scipy's docstrings); with a
    scipy without these decorators nothing is replaced.
    """
    if "scipy.sparse" not in sys.modules:
        with lazy_numpy_submodules():
            import scipy.sparse  # noqa: F401
    for name in _DOC_DECORATOR_MODULES:
        module = sys.modules.get(name)
        if module is not None and isinstance(getattr(module, "FunctionDoc", None), type):
            module.FunctionDoc = _UnchangedDoc


def import_igl():
    """The ``igl`` module (libigl's bindings), imported as the module docstring says."""
    igl = sys.modules.get("igl")
    if igl is None:
        with lazy_numpy_submodules():
            import igl
    return igl
