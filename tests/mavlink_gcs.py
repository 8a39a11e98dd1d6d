"""A ground station for the MAVLink tests: pymavlink's own connection and decoder, in the
controller's event loop, stamping every message on the controller's clock (the simulator's
virtual time), so rates and delays are judged in sim time, not by the machine's speed."""

from __future__ import annotations

import asyncio
import socket

from gimbal_vbac.service.mavlink import open_endpoint_module


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class GroundStation:
    """udpin on 127.0.0.1:port; ``received``: [(t_s, message)] in arrival order."""

    def __init__(self, port: int, clock, sysid: int = 255, compid: int = 190):
        self.mavutil = open_endpoint_module()
        self.conn = self.mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}",
                                                    source_system=sysid,
                                                    source_component=compid, dialect="common")
        self.clock = clock
        self.received: list[tuple[float, object]] = []
        self.sysid, self.compid = sysid, compid
        asyncio.get_running_loop().add_reader(self.conn.fd, self._on_readable)

    def _on_readable(self) -> None:
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                return
            if msg.get_type() != "BAD_DATA":
                self.received.append((self.clock.now(), msg))

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.conn.fd)
        self.conn.close()

    def of_type(self, name: str, since: float = -1.0):
        return [(t, m) for t, m in self.received if m.get_type() == name and t >= since]

    async def wait_for(self, name: str, since: float, timeout_s: float, cond=lambda m: True):
        """The first message of type name received at or after ``since`` (controller time)
        meeting cond, waiting up to timeout_s of controller time; None if none came."""
        t_end = self.clock.now() + timeout_s
        while True:
            for t, m in self.of_type(name, since):
                if cond(m):
                    return t, m
            if self.clock.now() >= t_end:
                return None
            await self.clock.sleep(0.002)

    def command_long(self, command: int, *params, target=(1, 154)) -> float:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(target[0], target[1], command, 0, *p)
        return self.clock.now()

    async def command(self, command: int, *params, target=(1, 154), timeout_s: float = 1.0):
        """Send COMMAND_LONG; (ack_result, ack delay s on the controller clock) or (None, None)."""
        t0 = self.command_long(command, *params, target=target)
        got = await self.wait_for("COMMAND_ACK", t0, timeout_s, lambda m: m.command == command)
        if got is None:
            return None, None
        return got[1].result, got[0] - t0
