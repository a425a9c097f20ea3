"""Old module paths that still import: ``formsim.plotting`` is ``formsim.outputs.plotting``.

formsim's modules moved into subpackages by layer (``model/``, ``backends/``,
``studies/``, ``outputs/``, ``cli/``). Code written against the flat layout keeps
working: importing an old path imports the new module and registers it under the old
name too, so both names give the same module object (and the same functions, for
``unittest.mock.patch``). The table is the record of what moved where.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys

__all__ = ["MOVED", "MOVED_NAMES", "install"]

#: old module path -> new module path
MOVED = {
    "formsim.graph": "formsim.model.graph",
    "formsim.formation": "formsim.model.formation",
    "formsim.obstacles": "formsim.model.obstacles",
    "formsim.potentials": "formsim.model.potentials",
    "formsim.sparse": "formsim.backends.sparse",
    "formsim.compare": "formsim.studies.compare",
    "formsim.sweep": "formsim.studies.sweep",
    "formsim.tune": "formsim.studies.tune",
    "formsim.output": "formsim.outputs.files",
    "formsim.plotting": "formsim.outputs.plotting",
    "formsim.animation": "formsim.outputs.animation",
    "formsim.report": "formsim.outputs.report",
    "formsim.protocols.linear": "formsim.protocols.linear_consensus",
    "formsim.protocols.terms": "formsim.protocols.paper",
}


#: names that left a moved module: old module -> {name: module that now holds it}
MOVED_NAMES = {
    "formsim.plotting": {
        "tuning_history": "formsim.studies.tune.figures",
        "tuning_slice": "formsim.studies.tune.figures",
    },
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old path and loads it as the module now at the new path."""

    def __init__(self):
        self._specs: dict = {}
        self._old: dict = {}

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        module = importlib.import_module(MOVED[spec.name])
        self._specs[module.__name__] = module.__spec__
        self._old[module.__name__] = spec.name
        return module

    def exec_module(self, module):
        # The module ran when it was imported under its new name. The import system has
        # just set its ``__spec__`` to the alias's; give it its own back, so that its
        # relative imports inside functions still resolve from its real package.
        module.__spec__ = self._specs[module.__name__]
        # Names that moved to another module are set on the old path's module object, so
        # that ``from formsim.plotting import tuning_history`` still works.
        for name, home in MOVED_NAMES.get(self._old[module.__name__], {}).items():
            if not hasattr(module, name):
                setattr(module, name, getattr(importlib.import_module(home), name))


def install() -> None:
    """Put the alias finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
