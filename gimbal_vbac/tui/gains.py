"""The Gains screen: exactly the tunables of the law that runs, changed by touch, applied live.

The active law (telemetry ``law``) decides the rows: ``proportional`` the adaptive gain
(control.gain, command set_gains), ``feedforward`` its correction gain, estimator bandwidth
and latency model (control.feedforward, set_feedforward), ``pid`` kp/ki/kd (control.pid,
set_pid). The starting values are the running ones (telemetry ``law_params``). Each number
has a − and a + stepper and opens the keypad when its value is tapped; a switch toggles.

Apply: validated by the config loader (against the whole file when there is one, so the
message is the loader's own line), sent to the controller, then saved -- to the config the
controller was started with (``GimbalApp.config_path``, from its hello), only the changed
keys, atomically, comments kept. A file tracked by git in a source checkout (a shipped
config) is saved only after "Save anyway".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

from textual import on, work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, VerticalScroll
from textual.screen import Screen
from textual.widgets import Button, Static

from ..config import ConfigError, FeedForwardConfig, GainConfig, PidConfig
from ..service.commands import RequestError, validate_command
from ..telemetry import Command, CommandKind, Telemetry
from .config_edit import candidate, parse_field, save_section, tracked_by_git
from .keypad import KeypadScreen
from .widgets import TouchButton

if TYPE_CHECKING:
    from .app import GimbalApp

__all__ = ["GainsScreen", "LawTuning", "TUNING", "STEPS"]


@dataclass(frozen=True)
class LawTuning:
    """What the Gains screen tunes for one law."""

    section: tuple[str, ...]          # config section of its tunables
    schema: type                      # its dataclass (units, ranges, docs)
    command: CommandKind              # the live command
    keys: tuple[str, ...]             # rows, in this order
    all_required: bool = False        # the command states every key (set_gains)

    @property
    def dotted(self) -> str:
        return ".".join(self.section)


TUNING = {
    "proportional": LawTuning(("control", "gain"), GainConfig, CommandKind.SET_GAINS,
                              ("lambda0", "lambda_inf", "slope"), all_required=True),
    "feedforward": LawTuning(("control", "feedforward"), FeedForwardConfig,
                             CommandKind.SET_FEEDFORWARD,
                             ("correction_gain", "filter_hz", "camera_latency_s",
                              "actuation_delay_s", "servo_lag_s", "transport_delay_s",
                              "latency_compensation")),
    "pid": LawTuning(("control", "pid"), PidConfig, CommandKind.SET_PID, ("kp", "ki", "kd")),
}
# One tap of a stepper (in the key's unit): about 2-10 % of a typical value.
STEPS = {"lambda0": 0.5, "lambda_inf": 0.5, "slope": 5.0, "correction_gain": 5.0,
         "filter_hz": 0.5, "camera_latency_s": 0.002, "actuation_delay_s": 0.002,
         "servo_lag_s": 0.002, "transport_delay_s": 0.0005, "kp": 0.5, "ki": 0.5, "kd": 0.01}


def fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class GainsScreen(Screen):
    """Tune the running law; see the module docstring."""

    BINDINGS = [Binding("escape", "app.pop_screen", "Back"),
                Binding("ctrl+s", "apply", "Apply")]
    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (90, "-wide")]

    def __init__(self, snapshot: Telemetry | None) -> None:
        """``snapshot``: the controller's telemetry (law and its running values)."""
        super().__init__()
        law = snapshot.law if snapshot is not None and snapshot.law in TUNING else "proportional"
        self.tuning = TUNING[law]
        self.law = law
        self.initial = self._running_values(snapshot)
        self.values: dict[str, Any] = dict(self.initial)
        self._confirm_save: dict[str, Any] | None = None

    def _running_values(self, t: Telemetry | None) -> dict[str, Any]:
        defaults = {f.name: f.default for f in fields(self.tuning.schema)}
        params = dict(t.law_params) if t is not None and t.frame_index >= 0 else {}
        if not params and t is not None and t.frame_index >= 0 and self.law == "proportional":
            params = dict(zip(("lambda0", "lambda_inf", "slope"), t.gains))
        return {k: params.get(k, defaults[k]) for k in self.tuning.keys}

    @property
    def gimbal_app(self) -> "GimbalApp":
        return self.app  # type: ignore[return-value]

    @property
    def status_text(self) -> str:
        return str(self.query_one("#settings-status", Static).render())

    def compose(self) -> ComposeResult:
        meta = {f.name: f.metadata for f in fields(self.tuning.schema)}
        yield Static(f"Gains · law {self.law} · {self.tuning.dotted}", id="settings-title")
        with VerticalScroll(id="gain-rows"):
            for key in self.tuning.keys:
                unit = meta[key].get("unit") or ""
                with Horizontal(classes="gain-row", id=f"row-{key}"):
                    if isinstance(self.values[key], bool):
                        yield Static(key, classes="gain-name")
                        yield TouchButton(fmt_value(self.values[key]), id=f"{key}-value",
                                          classes="gain-toggle")
                    else:
                        yield TouchButton("−", id=f"{key}-dec", classes="gain-step")
                        yield Static(f"{key}\n{unit}" if unit else key, classes="gain-name")
                        yield TouchButton(fmt_value(self.values[key]), id=f"{key}-value",
                                          classes="gain-value")
                        yield TouchButton("+", id=f"{key}-inc", classes="gain-step")
                    yield Static(meta[key].get("doc", ""), classes="gain-doc")
        path = self.gimbal_app.config_path
        yield Static(f"saves to: {path}" if path else "no config file: changes are not saved",
                     id="settings-file")
        yield Static("", id="settings-status")
        with Horizontal(id="settings-buttons"):
            yield TouchButton("Apply", id="apply", variant="success")
            yield TouchButton("Save anyway", id="save-anyway", variant="warning")
            yield TouchButton("▲", id="gains-up")
            yield TouchButton("▼", id="gains-down")
            yield TouchButton("Back", id="back")

    def on_mount(self) -> None:
        self.query_one("#save-anyway").display = False

    # -- editing ----------------------------------------------------------------------------
    def set_value(self, key: str, value: Any) -> None:
        """Set one row's value (a number, a bool, or raw keypad text to be validated)."""
        self.values[key] = value
        self.query_one(f"#{key}-value", Button).label = fmt_value(value)

    def step(self, key: str, direction: int) -> None:
        v = self.values[key]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            v = self.initial[key]
        step = STEPS.get(key, 0.1)
        new = round(round(v / step) * step + direction * step, 10)
        lo = self.tuning.schema.__dataclass_fields__[key].metadata
        if lo.get("gt") is not None and new <= lo["gt"] or lo.get("ge") is not None and new < lo["ge"]:
            return                       # a stepper never leaves the schema's range
        self.set_value(key, new)

    def set_status(self, text: str, error: bool = False) -> None:
        w = self.query_one("#settings-status", Static)
        w.update(text)
        w.set_class(error, "-error")

    @on(Button.Pressed, ".gain-step")
    def _stepped(self, event: Button.Pressed) -> None:
        key, _, which = (event.button.id or "").rpartition("-")
        self.step(key, +1 if which == "inc" else -1)

    @on(Button.Pressed, ".gain-toggle")
    def _toggled(self, event: Button.Pressed) -> None:
        key = (event.button.id or "").removesuffix("-value")
        self.set_value(key, not bool(self.values[key]))

    @on(Button.Pressed, ".gain-value")
    def _keypad(self, event: Button.Pressed) -> None:
        key = (event.button.id or "").removesuffix("-value")

        def done(text: str | None) -> None:
            if text is not None:
                self.set_value(key, parse_field(text))
        self.app.push_screen(KeypadScreen(f"{self.tuning.dotted}.{key}",
                                          fmt_value(self.values[key])), done)

    @on(Button.Pressed, "#gains-up")
    def _up(self) -> None:
        self.query_one("#gain-rows").scroll_page_up(animate=False)

    @on(Button.Pressed, "#gains-down")
    def _down(self) -> None:
        self.query_one("#gain-rows").scroll_page_down(animate=False)

    @on(Button.Pressed, "#back")
    def _back(self) -> None:
        self.app.pop_screen()

    # -- apply: validate, send, save ----------------------------------------------------------
    def changes(self) -> dict[str, Any]:
        """What Apply sends: every key for set_gains, else the keys that differ."""
        if self.tuning.all_required:
            return dict(self.values)
        return {k: v for k, v in self.values.items() if v != self.initial[k]}

    @on(Button.Pressed, "#apply")
    def _apply(self) -> None:
        self.action_apply()

    def action_apply(self) -> None:
        raw = self.changes()
        if not raw:
            self.set_status("nothing changed")
            return
        self.query_one("#save-anyway").display = False
        self.set_status("checking…")
        self._check(raw)

    @work(thread=True, group="config", exclusive=True)
    def _check(self, raw: dict) -> None:
        """Validate with the config loader (against the whole file when there is one)."""
        path = self.gimbal_app.config_path
        try:
            if path:
                candidate(path, raw, self.tuning.section)
            args = validate_command(self.tuning.command, raw)
        except ConfigError as exc:
            self.app.call_from_thread(self.set_status, "\n".join(exc.errors), True)
            return
        except RequestError as exc:
            field = (exc.field or "").removeprefix("args.")
            self.app.call_from_thread(self.set_status, f"{self.tuning.dotted}.{field}: "
                                                        f"{exc.message}", True)
            return
        self.app.call_from_thread(self._send, args)

    @work(group="command", exclusive=True)
    async def _send(self, args: dict[str, Any]) -> None:
        res = await self.gimbal_app.execute(Command(self.tuning.command, args))
        if not res.ok:
            self.set_status(f"controller refused: {res.message}", True)
            return
        self.initial.update(args)
        if self.gimbal_app.config_path:
            self.set_status("applied; saving…")
            self._save(args, confirmed=False)
        else:
            self.set_status("applied (no config file: not saved)")

    @on(Button.Pressed, "#save-anyway")
    def _save_anyway(self) -> None:
        if self._confirm_save is not None:
            self.query_one("#save-anyway").display = False
            self._save(self._confirm_save, confirmed=True)

    @work(thread=True, group="config", exclusive=True)
    def _save(self, args: dict[str, Any], confirmed: bool) -> None:
        path = self.gimbal_app.config_path
        checkout = None if confirmed else tracked_by_git(path)
        if checkout is not None:
            self._confirm_save = dict(args)
            self.app.call_from_thread(self._ask_to_save, path, checkout)
            return
        try:
            save_section(path, args, self.tuning.section)
        except ConfigError as exc:
            self.app.call_from_thread(self.set_status, "\n".join(exc.errors), True)
            return
        except OSError as exc:
            self.app.call_from_thread(self.set_status, f"applied, but cannot write {path}: "
                                                        f"{exc.strerror or exc}", True)
            return
        self._confirm_save = None
        self.app.call_from_thread(self.set_status, f"applied and saved to {path}")

    def _ask_to_save(self, path: str, checkout: str) -> None:
        self.set_status(f"applied; not saved: {path} is tracked by git in the source "
                        f"checkout {checkout}. Save anyway?")
        self.query_one("#save-anyway").display = True
