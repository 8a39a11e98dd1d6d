"""Control modes beyond holding the locked view (issue 9; docs/modes.md).

``control.mode`` picks one of :data:`MODES`:

- ``hold``: the locked view, held by :class:`gimbal_vbac.control.core.ControlCore`;
- ``centre``: :class:`~gimbal_vbac.modes.centre.CentreController` keeps a target's centroid at
  an image point (PI law on pan/tilt, hold and search when the target is lost), with
  :class:`~gimbal_vbac.modes.centre.TargetSelector` saying which features are the target;
- ``slew``: :class:`~gimbal_vbac.modes.slew.SlewController` goes to a saved view
  (:mod:`gimbal_vbac.modes.views`) along a planned geodesic;
- ``dct``: :class:`~gimbal_vbac.modes.dct.DctController`, direct visual servoing on DCT
  coefficients of a low-resolution image, for scenes without corners;
- ``follow``: the hold law with the axes of ``control.follow`` following the hand slowly
  (:class:`~gimbal_vbac.modes.follow.FollowController` moves its desired features).

Commanded attitudes (MAVLink, the ``set_attitude`` command) are planned moves in any of
them (:class:`~gimbal_vbac.modes.attitude.AttitudeMove`).

Every controller returns :class:`gimbal_vbac.control.output.ControlOutput`, so the controller sends the
setpoint the same way whatever the mode. Each module has a ``*_report`` function giving the
mode's fields of the sim report.
"""

from __future__ import annotations

from typing import Optional, Union

from ..camera.model import CameraModel
from ..config import Config
from ..vocabulary import MODES
from .centre import CentreController, TargetError, TargetSelector, centre_report
from .dct import DctController, dct_report
from .slew import SlewController, slew_report
from .views import MatchError, SavedView, ViewError, ViewStore, make_view, match_view


__all__ = ["MODES", "controller_for", "CentreController", "TargetSelector", "TargetError",
           "SlewController", "DctController", "SavedView", "ViewStore", "ViewError",
           "MatchError", "make_view", "match_view", "centre_report", "slew_report",
           "dct_report"]

ModeController = Union[CentreController, SlewController, DctController]


def controller_for(cfg: Config, camera: CameraModel,
                   mode: Optional[str] = None) -> Optional[ModeController]:
    """The controller of ``mode`` (default cfg.control.mode); None for 'hold' (ControlCore).

    camera: the calibration at the capture size (the frames and TrackResult.px pixels).
    """
    mode = cfg.control.mode if mode is None else mode
    if mode in ("hold", "follow"):       # the hold law (follow moves its desired features)
        return None
    if mode == "centre":
        return CentreController(cfg, camera=camera)
    if mode == "slew":
        return SlewController(cfg, camera)
    if mode == "dct":
        return DctController(cfg, camera)
    raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
