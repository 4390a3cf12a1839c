"""Sampling: what every patch pixel reads from the source (``geometry``, through the source camera's rays for ray
layouts: ``rays``), colour patches by ``grid_sample`` or slicing, and ground-truth depth into the patch cameras
(``extract``). Everything a layout or its camera fixes is built once and kept in ``geometry_cache.GEOMETRY_CACHE``."""
