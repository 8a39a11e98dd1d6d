"""Where ``identify`` runs: the board or the simulated gimbal (docs/identify.md, "On the
simulator"). Only the frame source, the serial port and the clock differ; the
:class:`~gimbal_vbac.ident.procedure.Identifier` is the same.

- the board (``camera.source`` v4l2 or replay): ``camera.sources.make_source``, the serial
  port of ``serial.port``, the wall clock;
- the simulator (``camera.source: sim``): the virtual-time harness of ``gimbal-vbac sim``
  (:class:`~gimbal_vbac.sim.harness.VirtualSimSource`: rendered camera, simulated firmware
  behind a real pty, the plant ``sim.plant`` describes), so an identification of 45 s of
  simulated time takes what the machine needs, identically for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from ..camera.model import CalibrationError, CameraModel, load_calibration
from ..clock import Clock, MonotonicClock, VirtualClock
from ..config import Config, replace_in
from ..errors import UsageError
from ..link.serial_link import SerialLink
from .procedure import Identifier

__all__ = ["Rig", "board_rig", "sim_rig", "make_identifier"]


@dataclass
class Rig:
    source: Any
    link: SerialLink
    clock: Clock
    camera: CameraModel
    world: Any = None               # the SimWorld (simulator only): the plant's truth


def _camera(cfg: Config) -> CameraModel:
    try:
        return load_calibration(cfg.calibration.file)
    except CalibrationError as exc:
        raise UsageError(str(exc)) from None


def board_rig(cfg: Config) -> Rig:
    from ..camera.sources import make_source
    camera = _camera(cfg)
    clock = MonotonicClock()
    return Rig(make_source(cfg), SerialLink(cfg.serial, cfg.servos, clock=clock), clock, camera)


def sim_rig(cfg: Config, world=None) -> Rig:
    """The simulated gimbal on the virtual clock. ``world``: a SimWorld to use (tests give
    one whose plant or calibration differs from ``cfg``'s: the config the identification
    runs with is then wrong about the plant, as a real one can be)."""
    from ..sim.closed_loop import make_world
    from ..sim.harness import VirtualSimSource
    world = world if world is not None else make_world(cfg)
    clock = VirtualClock()
    source = VirtualSimSource(world, world.cfg, clock, processing_s=cfg.sim.processing_ms / 1e3)
    link = SerialLink(replace_in(cfg, "serial.port", source.pty.path).serial, cfg.servos,
                      clock=clock)
    source.link = link
    return Rig(source, link, clock, _camera(cfg), world)


def make_identifier(cfg: Config, rig: Rig, **kw) -> Identifier:
    ident = Identifier(cfg, rig.source, rig.link, rig.clock, camera=rig.camera, **kw)
    if rig.world is not None:
        # the harness holds virtual time still while the link is mid-exchange
        rig.source.hold_time = lambda: ident.arming
    return ident


def is_sim(cfg: Config) -> bool:
    return cfg.camera.source == "sim"


def rig_for(cfg: Config, world: Optional[Any] = None) -> Rig:
    return sim_rig(cfg, world) if is_sim(cfg) else board_rig(cfg)
