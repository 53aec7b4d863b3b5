"""Where the graph's DDS traffic may go: local host by default, other machines only when asked.

Every OPTED process starts rclpy through `init` here. The discovery range and static peers are
ROS 2's own environment variables (`ROS_AUTOMATIC_DISCOVERY_RANGE`, `ROS_STATIC_PEERS`, read by
the RMW when a context starts); the domain id goes to `rclpy.init(domain_id=...)`.

| setting | default | explicit choice |
|---|---|---|
| discovery range | `ROS_AUTOMATIC_DISCOVERY_RANGE` if the user exported it, else `LOCALHOST` | `--discovery subnet` (other machines on the subnet), `off`, `localhost` |
| static peers | `ROS_STATIC_PEERS` if exported, else none | `--static-peers host1;host2` (unicast peers, e.g. a worker group on another machine) |
| domain id | `ROS_DOMAIN_ID` if exported, else 0 | `--domain-id N` (0..232, the RMW's limit on Linux; 0..101 and 215..232 never clash with ephemeral ports) |

Crossing machines is therefore always a deliberate act: a flag on the command line or a
variable the user exported; nothing in the project widens discovery by itself.
"""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from typing import MutableMapping

RANGES = {'localhost': 'LOCALHOST', 'subnet': 'SUBNET', 'off': 'OFF',
          'system_default': 'SYSTEM_DEFAULT'}
DEFAULT_RANGE = 'LOCALHOST'


MAX_DOMAIN_ID = 232        # the largest id whose ports fit below 65535 (DDS port mapping, Linux)


def _valid_domain(domain_id: int) -> bool:
    return 0 <= domain_id <= MAX_DOMAIN_ID


@dataclass(frozen=True)
class NetworkConfig:
    """None fields fall back to the exported ROS variable, then to the local-host default."""
    discovery: str | None = None
    static_peers: str | None = None
    domain_id: int | None = None

    def __post_init__(self):
        if self.discovery is not None and self.discovery.lower() not in RANGES:
            raise ValueError(f"NetworkConfig.discovery: '{self.discovery}' is not one of "
                             f"{sorted(RANGES)}")
        if self.domain_id is not None and not _valid_domain(self.domain_id):
            raise ValueError(f'NetworkConfig.domain_id: {self.domain_id} is outside '
                             f'0..{MAX_DOMAIN_ID} (the domain ids the RMW supports on Linux)')
        if self.static_peers is not None and any(c.isspace() for c in self.static_peers.strip()):
            raise ValueError(f"NetworkConfig.static_peers: '{self.static_peers}' must be "
                             "';'-separated host names or addresses without spaces")


def resolve(config: NetworkConfig, env: MutableMapping[str, str] = os.environ) -> dict:
    """The settings that take effect: {'discovery', 'static_peers', 'domain_id'}; raises a
    ValueError naming the variable when an exported value is malformed."""
    discovery = RANGES[config.discovery.lower()] if config.discovery is not None else \
        env.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '').strip().upper() or DEFAULT_RANGE
    if discovery not in RANGES.values():
        raise ValueError(f"ROS_AUTOMATIC_DISCOVERY_RANGE: '{discovery}' is not one of "
                         f"{sorted(RANGES.values())}")
    peers = config.static_peers if config.static_peers is not None else \
        env.get('ROS_STATIC_PEERS', '')
    if config.domain_id is not None:
        domain = config.domain_id
    else:
        text = env.get('ROS_DOMAIN_ID', '').strip() or '0'
        try:
            domain = int(text)
        except ValueError:
            raise ValueError(f"ROS_DOMAIN_ID: '{text}' is not an integer") from None
        if not _valid_domain(domain):
            raise ValueError(f'ROS_DOMAIN_ID: {domain} is outside 0..{MAX_DOMAIN_ID}')
    return {'discovery': discovery, 'static_peers': peers, 'domain_id': domain}


def apply(config: NetworkConfig = NetworkConfig(),
          env: MutableMapping[str, str] = os.environ) -> dict:
    """Write the discovery settings into the environment the RMW reads; returns `resolve`."""
    settings = resolve(config, env)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = settings['discovery']
    if settings['static_peers']:
        env['ROS_STATIC_PEERS'] = settings['static_peers']
    else:
        env.pop('ROS_STATIC_PEERS', None)
    return settings


def init(config: NetworkConfig = NetworkConfig(), **kwargs) -> dict:
    """`rclpy.init(**kwargs)` with the discovery range, peers and domain id of `config`."""
    import rclpy
    settings = apply(config)
    rclpy.init(domain_id=settings['domain_id'], **kwargs)
    return settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        'network', 'DDS discovery (default: this machine only; see opted_common/ros/network.py)')
    group.add_argument('--discovery', choices=sorted(RANGES), default=None,
                       help='discovery range (default: ROS_AUTOMATIC_DISCOVERY_RANGE, else '
                            'localhost); subnet lets graphs on other machines join')
    group.add_argument('--static-peers', default=None, metavar='HOSTS',
                       help="';'-separated unicast peers (default: ROS_STATIC_PEERS)")
    group.add_argument('--domain-id', type=int, default=None,
                       help='ROS domain id (default: ROS_DOMAIN_ID, else 0)')


def from_arguments(args: argparse.Namespace) -> NetworkConfig:
    try:
        return NetworkConfig(args.discovery, args.static_peers, args.domain_id)
    except ValueError as exc:
        raise SystemExit(f'network settings: {exc}') from None
