"""Planning: the patch cameras of a layout, chosen for a source camera and a model's constraints.

``plan`` checks the arguments and dispatches: pinhole sources go to the pinhole planner (``pinhole``, with
``intervals`` for where a patch may be centred, ``coverage`` for what a layout sees and ``footprints`` for the
closed forms of both), other cameras to the field-of-view planner (``fov``). ``patch`` holds what they produce
(``PatchCamera``, ``PatchLayout``, ``make_patch``); ``geometry`` the rotations, homographies and rays they share.
"""
