"""The driver's sources by name: each one is a link (where the bytes come from) and the
packet protocol (``core.protocols.PROTOCOLS``) that decodes them unless the driver's
``protocol`` parameter names another of the same core.

A new source is one module plus one ``Source`` line here; the driver's
``source`` parameter takes its choices from ``SOURCES``. Link classes are
imported only when their source is used (pyserial, sockets, the simulator).
``make_link(node)`` gets the driver node, whose ``cfg`` holds the parameters
and whose callbacks (``on_bytes``, ``on_packet`` / ``on_packets``, ``on_readings``, ``_log``)
receive what the link reads.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from wimu_ros.core import protocols
from wimu_ros.core.registry import Registry


@dataclass(frozen=True)
class Source:
    name: str
    protocol: str                 # its default protocol: a key of core.protocols.PROTOCOLS
    help: str
    make_link: Callable[[Any], Any]
    device_path: bool = False
    """Reads a serial device by its path (the ``port`` setting; for shimmer3 the driver's
    ``shimmer3_ports``): ``wimu calibrate`` refuses a ``--port`` that does not exist."""


def _serial(node):
    from wimu_ros.links.serial_link import SerialLink
    return SerialLink(node.cfg['port'], node.on_bytes, node._log, baud=int(node.cfg['baud']))


def _sf(node):
    from wimu_ros.links.sf import SfLink
    return SfLink(node.cfg['sf_host'], node.on_packet, node._log, port=int(node.cfg['sf_port']),
                  on_packets=getattr(node, 'on_packets', None))


def _sim(node):
    from wimu_ros.links.sim_link import SimLink
    from wimu_ros.nodes.params import parse_sensors
    cfg = node.cfg
    return SimLink(node.on_bytes, node._log, protocol=cfg['sim_protocol'], speed=cfg['sim_speed'],
                   rate_hz=cfg['rate_hz'], gyro=bool(cfg['sim_gyro']),
                   node_ids=sorted(parse_sensors(cfg['sensors'])))


def _shimmer3(node):
    from wimu_ros.links.shimmer3_link import Shimmer3Links, Shimmer3PortLink
    cfg = node.cfg
    return Shimmer3Links([Shimmer3PortLink(unit, node.on_readings, node._log, baud=int(cfg['baud']),
                                           timeout=float(cfg['shimmer3_timeout']),
                                           stream_timeout=float(cfg['stale_timeout']))
                          for unit in node.core.units])


SOURCES = Registry('source', (
    Source('serial', 'wimu', 'TinyOS base station on a serial port (`port`, `baud`)', _serial, True),
    Source('sf', 'wimu', 'TinyOS SerialForwarder over TCP (`sf_host`, `sf_port`)', _sf),
    Source('sim', 'wimu', 'the simulated arm, frames fed directly (no pty)', _sim),
    Source('shimmer3', 'shimmer3', 'Shimmer3 units over Bluetooth serial, one port each '
           '(`shimmer3_ports`)', _shimmer3, True),
))


def protocol_for(source: Source, name: str = protocols.AUTO) -> protocols.Protocol:
    """The driver's packet protocol: ``auto`` is the source's own; another must be driven by
    the same core (``core.protocols``: a TinyOS link carries packets, a Shimmer3 port units)."""
    own = protocols.PROTOCOLS.entry(source.protocol)
    if name == protocols.AUTO:
        return own
    entry = protocols.PROTOCOLS.entry(name)
    if entry.core != own.core:
        fits = ', '.join(protocols.PROTOCOLS.names((protocols.AUTO,), lambda p: p.core == own.core))
        raise ValueError(f'{name!r} does not fit source {source.name!r}; allowed: {fits}')
    return entry
