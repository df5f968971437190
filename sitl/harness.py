"""In-process harness for the flight-controller flavours: a flavour ticking on a real World with messages
handed to it directly (no sockets), as the flavour tests drive it. The same loop as `SitlServer.step`/`poll`."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as m

from sitl.autopilot.ardupilot import ArduPilotFlavour
from sitl.autopilot.attitude import ArduAttitudeController, ArduAttitudeParams
from sitl.autopilot.climb import ClimbRateController, ClimbRateParams
from sitl.autopilot.flavour import Flavour, FlavourConfig, Outgoing
from sitl.autopilot.mixer import MixerParams, QuadXMixer
from sitl.physics.presets import load_preset
from sitl.physics.types import LoadCellSample
from sitl.physics.world import World, WorldScenario

GCS = (1, 191)


def with_source(msg: m.MAVLink_message, src: tuple[int, int] = GCS) -> m.MAVLink_message:
    msg._header = m.MAVLink_header(msg.id, srcSystem=src[0], srcComponent=src[1])
    return msg


class Sim:
    """A flavour on a real World (x680, seed 7) at 1 kHz, driven by pymavlink message objects from 1/191;
    records (time, Outgoing) of everything it sends."""

    def __init__(self, flavour_cls: type[Flavour] = ArduPilotFlavour, **config: object) -> None:
        self.world = World(load_preset("x680"), WorldScenario(), 7)
        att = ArduAttitudeParams()
        self.f = flavour_cls(
            FlavourConfig(**config),  # type: ignore[arg-type]
            ArduAttitudeController(att),
            QuadXMixer(MixerParams()),
            ClimbRateController(ClimbRateParams()),
            att.ardupilot_params() if flavour_cls is ArduPilotFlavour else None,
        )
        self.f.add_link(0)
        self.log: list[tuple[float, Outgoing]] = []
        # False: tick with the state itself; True: with `World.state` (built only when read) and `World.imu_truth`,
        # as the server does
        self.lazy_state = False
        self.last = None
        self.load_cell: LoadCellSample | None = None

    @property
    def t(self) -> float:
        return self.world.time_s

    def send(self, msg: m.MAVLink_message, link: int = 0) -> list[Outgoing]:
        out = self.f.handle_message(self.t, with_source(msg), link)
        self.log.extend((self.t, o) for o in out)
        return out

    def cmd(self, command: int, *params: float, link: int = 0) -> list[Outgoing]:
        p = [*params, *([0.0] * (7 - len(params)))]
        return self.send(m.MAVLink_command_long_message(1, 1, command, 0, *p), link)

    def setpoint(self, q: tuple[float, ...], thrust: float, type_mask: int = 7) -> None:
        self.send(m.MAVLink_set_attitude_target_message(0, 1, 1, type_mask, list(q), 0.0, 0.0, 0.0, thrust))

    def run(self, seconds: float, q: tuple[float, ...] | None = None, thrust: float = 0.0, rate_hz: float = 50.0):
        every = round(1000 / rate_hz)
        for i in range(round(seconds * 1000)):
            if q is not None and i % every == 0:
                self.setpoint(q, thrust)
            w = self.world
            if self.lazy_state:  # as the server ticks
                self.last = self.f.tick(
                    self.t, w.state, w.attitude_sample(), w.position_sample(), self.load_cell, w.imu_truth
                )
            else:
                self.last = self.f.tick(self.t, w.state(), w.attitude_sample(), w.position_sample(), self.load_cell)
            self.log.extend((self.t, o) for o in self.last.outgoing)
            w.step(self.last.motor_pwm_us, self.last.servo_angle_cmd_rad)
        return self.last

    def sent(self, mtype: str, since: float = 0.0, component: int = 1, link: int | None = None):
        return [
            (t, o.msg)
            for t, o in self.log
            if t >= since
            and o.msg.get_type() == mtype
            and o.component == component
            and (link is None or o.link in (None, link))
        ]

    def heartbeat(self) -> m.MAVLink_message:
        return self.f._msg_heartbeat()

    def texts(self, since: float = 0.0) -> list[str]:
        return [msg.text for _, msg in self.sent("STATUSTEXT", since)]


def ack_of(out: list[Outgoing]) -> m.MAVLink_message:
    """The one COMMAND_ACK among `out`."""
    acks = [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"]
    if len(acks) != 1:
        raise LookupError(f"expected one COMMAND_ACK, got {len(acks)}")
    return acks[0]
