"""``OffboardWatch``: when PX4 SITL first enters OFFBOARD, seen on its onboard payload link.

``flowdrone px4-sitl`` runs PX4 on FlowDrone's simulator for a client it does not know (``flowdrone fly
--backend mavsdk``, a script): the mission's wind must start when that client's controller takes over,
as the wind-tunnel operator's fans did (the paper, Sec. V-A). PX4 SITL's ``rcS`` opens an onboard link
from UDP 14280+N to 14030+N (meant for a camera, 4 kB/s) that nobody else uses: this listens there,
asks PX4 for its HEARTBEAT at 20 Hz (MAV_CMD_SET_MESSAGE_INTERVAL) and calls ``on_offboard`` at the first
heartbeat in PX4's OFFBOARD mode (custom main mode 6), within 50 ms of PX4 time of the switch.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

PAYLOAD_REMOTE_PORT = 14030  # + instance: where PX4 sends its onboard payload link
PX4_MAIN_MODE_OFFBOARD = 6  # px4_custom_mode.h: main mode in bits 16..23 of custom_mode
HEARTBEAT_INTERVAL_US = 50_000


def is_offboard(custom_mode: int) -> bool:
    return (custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, watch: OffboardWatch) -> None:
        self.watch = watch

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.watch._on_datagram(data, addr)


class OffboardWatch:
    def __init__(self, instance: int, on_offboard: Callable[[], Any], sysid: int | None = None) -> None:
        self.port = PAYLOAD_REMOTE_PORT + instance
        self.sysid = sysid if sysid is not None else instance + 1  # PX4 SITL: MAV_SYS_ID = instance + 1
        self.on_offboard = on_offboard
        self.seen_offboard = False
        self.heartbeats = 0
        self._mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=191)
        self._transport: asyncio.DatagramTransport | None = None
        self._px4: tuple[str, int] | None = None
        self._asked = 0

    async def __aenter__(self) -> Self:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=("127.0.0.1", self.port)
        )
        self._transport = transport  # type: ignore[assignment]
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # a bad datagram costs only itself
            return
        for msg in msgs:
            if (
                msg.get_type() != "HEARTBEAT"
                or msg.get_srcSystem() != self.sysid
                or msg.get_srcComponent() != 1
            ):
                continue
            self.heartbeats += 1
            if self._px4 is None or self._asked < 3:  # ask (again, in case it was lost) for 20 Hz
                self._px4 = addr
                self._ask_rate()
            if not self.seen_offboard and is_offboard(msg.custom_mode):
                self.seen_offboard = True
                result = self.on_offboard()
                if asyncio.iscoroutine(result):
                    task = asyncio.ensure_future(result)
                    task.add_done_callback(_report)

    def _ask_rate(self) -> None:
        if self._transport is None or self._px4 is None:
            return
        cmd = self._mav.command_long_encode(
            self.sysid, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT, HEARTBEAT_INTERVAL_US, 0, 0, 0, 0, 0,
        )  # fmt: skip
        self._transport.sendto(cmd.pack(self._mav), self._px4)
        self._asked += 1


def _report(task: asyncio.Future[Any]) -> None:
    with contextlib.suppress(asyncio.CancelledError):
        exc = task.exception()
        if exc is not None:
            log.warning("keying the wind at offboard failed: %s", exc)
