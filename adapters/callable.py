"""``callable``: any function or module that already follows the core contract, plus its constraints.

The adapter lives in the core (``patchwrap.model.adapter.CallableAdapter``), since ``PatchWrapper`` runs every
bare callable through it.
"""

from patchwrap.model.adapter import CallableAdapter

__all__ = ["CallableAdapter"]
