"""Control modes beyond holding the locked view (issue 9; docs/modes.md).

``control.mode`` picks one of :data:`MODES`:

- ``hold``: the locked view, held by :class:`gimbal_vbac.control.ControlCore`;
- ``centre``: :class:`~gimbal_vbac.modes.centre.CentreController` keeps a target's centroid at
  an image point (PI law on pan/tilt, hold and search when the target is lost);
- ``slew``: :class:`~gimbal_vbac.modes.slew.SlewController` goes to a saved view
  (:mod:`gimbal_vbac.modes.views`) along a planned geodesic;
- ``dct``: :class:`~gimbal_vbac.modes.dct.DctController`, direct visual servoing on DCT
  coefficients of a low-resolution image, for scenes without corners.

Every controller returns :class:`gimbal_vbac.control.ControlOutput`, so the app sends the
setpoint the same way whatever the mode. Each module has a ``*_report`` function giving the
mode's fields of the sim report.
"""

MODES = ("hold", "centre", "slew", "dct")

__all__ = ["MODES"]
