"""The SITL routes like ArduPilot (MAVLink_routing.cpp): the pure rule, then over real bytes between a companion on
one endpoint and a ground station on another."""

from __future__ import annotations

import time

from sitl.loopback import Client, free_udp_port, sitl_process
from sitl.server import MavlinkRouter

COMPANION, GCS = (1, 191), (255, 190)


def _router() -> MavlinkRouter:
    r = MavlinkRouter(system_id=1)
    r.learn(0, *COMPANION)
    r.learn(1, *GCS)
    return r


def test_broadcasts_go_to_every_other_link_heard_on() -> None:
    r = _router()
    r.learn(2, 0, 0)  # system 0 is no route
    assert r.route(0, "STATUSTEXT", *COMPANION, -1, -1) == ((1,), True)  # no target field
    assert r.route(0, "COMMAND_LONG", *COMPANION, 0, 0) == ((1,), True)  # target system 0
    assert r.route(1, "PARAM_REQUEST_LIST", *GCS, 1, 0) == ((0,), True)  # every component of this system


def test_a_message_for_the_flight_controller_alone_is_not_forwarded() -> None:
    r = _router()
    assert r.route(0, "SET_ATTITUDE_TARGET", *COMPANION, 1, 1) == ((), True)


def test_a_message_for_another_component_or_system_goes_where_it_was_heard() -> None:
    r = _router()
    # the GCS commanding the companion (an operator abort): forwarded to it, not handled by the flight controller
    assert r.route(1, "COMMAND_LONG", *GCS, 1, 191) == ((0,), False)
    assert r.route(0, "COMMAND_ACK", *COMPANION, 255, 190) == ((1,), False)
    # an unknown component of this system: handled here (ArduPilot 1e); an unknown system: dropped
    assert r.route(1, "COMMAND_LONG", *GCS, 1, 42) == ((), True)
    assert r.route(1, "COMMAND_LONG", *GCS, 7, 1) == ((), False)


def test_heartbeats_skip_the_links_the_sender_is_on_and_radio_stays() -> None:
    r = _router()
    assert r.route(0, "HEARTBEAT", *COMPANION, -1, -1) == ((1,), True)
    r.learn(1, *COMPANION)  # the companion heard on both links (a loop): its heartbeat goes nowhere
    assert r.route(0, "HEARTBEAT", *COMPANION, -1, -1) == ((), True)
    assert r.route(0, "RADIO_STATUS", *COMPANION, -1, -1) == ((), True)


def test_the_ground_station_receives_the_companions_messages_over_the_wire() -> None:
    port_c, port_g = free_udp_port(), free_udp_port()
    args = ["--mavlink", f"udpin:127.0.0.1:{port_c}", "--mavlink", f"udpin:127.0.0.1:{port_g}", "--lockstep"]
    with sitl_process(args, startup_s=1.0):
        companion, gcs = Client(port_c, *COMPANION), Client(port_g, *GCS)
        try:
            # the companion is heard first: until the simulator has learned its route, a command addressed to it is
            # the flight controller's to handle (ArduPilot's routing, `route` in sitl/server.py), and a first command
            # sent before its first HEARTBEAT was answered once (a fresh-clone run on 2 workers). Its HEARTBEAT
            # forwarded to the ground station shows the route is known.
            learned = time.monotonic() + 10.0
            heard = False
            while not heard and time.monotonic() < learned:
                gcs.heartbeat()
                companion.heartbeat()
                while (m := gcs.recv(0.05)) is not None:
                    heard = heard or (
                        m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == COMPANION
                    )
            assert heard, "the companion's HEARTBEAT never reached the ground station"
            got: dict[str, list] = {}
            end = time.monotonic() + 15.0
            while time.monotonic() < end and not {"STATUSTEXT", "NAMED_VALUE_FLOAT", "COMMAND_LONG"} <= set(got):
                gcs.heartbeat()
                companion.heartbeat()
                companion.mav.statustext_send(6, b"uam: phase hold", 0, 0)
                companion.mav.named_value_float_send(0, b"FCMD", 5.0)
                gcs.mav.command_long_send(1, 191, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
                for who, c in (("gcs", gcs), ("companion", companion)):
                    while (m := c.recv(0.05)) is not None:
                        if (m.get_srcSystem(), m.get_srcComponent()) in (COMPANION, GCS):
                            got.setdefault(m.get_type(), []).append((who, m))
            assert any(who == "gcs" and m.text == "uam: phase hold" for who, m in got.get("STATUSTEXT", []))
            assert any(who == "gcs" and m.name == "FCMD" and m.value == 5.0 for who, m in got["NAMED_VALUE_FLOAT"])
            # the GCS's command reached the companion, and the flight controller did not answer it in its stead
            assert all(who == "companion" for who, _ in got["COMMAND_LONG"])
            assert not [m for m in gcs.acks if m.command == 31010]
            # nothing comes back to its sender
            assert all(who == "gcs" for who, _ in got["STATUSTEXT"] + got["NAMED_VALUE_FLOAT"])
        finally:
            companion.close()
            gcs.close()
