"""Planning: the patch cameras of a layout (``PatchCamera``, ``PatchLayout``), chosen for a source camera and a
model's constraints. Pinhole sources go through the homography planner, other cameras through the
field-of-view planner (``fov``)."""
