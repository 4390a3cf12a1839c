"""Slow, obvious versions of patchwrap's fast routines, kept for the tests that compare the two.

Test modules import them by module (``from reference.pinhole import spans_reference``); tests/ is on the path
as it is for ``standins``. None of this is part of the package.
"""
