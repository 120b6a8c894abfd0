"""The ROS environment every tool sets up: the Fast DDS profile that lets more than 32 processes of one
host find each other under LOCALHOST discovery (dhc_msgs_py.ros_env's docstring says why)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

from dhc_msgs_py import ros_env
from dhc_msgs_py.ros_env import PROFILES_ENV, discovery_port, setup_ros_env

NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def _profile(env: dict) -> ET.Element:
    return ET.parse(env[PROFILES_ENV]).getroot()


def test_localhost_runs_get_every_participant_id_of_their_domain_as_initial_peers():
    env = setup_ros_env(env={"ROS_DOMAIN_ID": "17"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    participant = _profile(env).find("p:participant", NS)
    assert participant.get("is_default_profile") == "true"
    peers = participant.findall("p:rtps/p:builtin/p:initialPeersList/p:locator/p:udpv4", NS)
    ports = [int(p.find("p:port", NS).text) for p in peers]
    assert {p.find("p:address", NS).text for p in peers} == {"127.0.0.1"}
    # Far past rmw_fastrtps's own 32, and every port inside domain 17's range, none in domain 18's.
    assert ports == [discovery_port(17, i) for i in range(120)]
    assert ports[0] == 7400 + 250 * 17 + 10 and max(ports) < discovery_port(18, 0) - 10
    # The data goes over loopback UDP: the participant announces no shared-memory locator.
    data = participant.findall("p:rtps/p:defaultUnicastLocatorList/p:locator", NS)
    assert [[c.tag.split("}")[1] for c in loc] for loc in data] == [["udpv4"]]
    assert data[0].find("p:udpv4/p:address", NS).text == "127.0.0.1"


def test_the_profile_follows_the_domain_and_leaves_other_setups_alone(tmp_path):
    first = setup_ros_env(env={"ROS_DOMAIN_ID": "17"})
    moved = setup_ros_env(env={"ROS_DOMAIN_ID": "23", PROFILES_ENV: first[PROFILES_ENV]})  # a child in another domain
    assert moved[PROFILES_ENV] != first[PROFILES_ENV]
    ports = [int(p.text) for p in _profile(moved).iter(f"{{{NS['p']}}}port")]
    assert ports[0] == discovery_port(23, 0)
    own = tmp_path / "mine.xml"
    own.write_text("<profiles/>")
    assert setup_ros_env(env={"ROS_DOMAIN_ID": "17", PROFILES_ENV: str(own)})[PROFILES_ENV] == str(own)
    for other in ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}, {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        assert PROFILES_ENV not in setup_ros_env(env={"ROS_DOMAIN_ID": "17", **other})
    assert ros_env.PARTICIPANT_IDS == 120


def test_static_peers_on_other_hosts_keep_fast_dds_defaults():
    """LOCALHOST plus ROS_STATIC_PEERS reaches other hosts: the loopback-only profile would hide this
    participant from them, so it is not set, and a profile inherited from a launching parent is dropped."""
    peers = {"ROS_DOMAIN_ID": "17", "ROS_STATIC_PEERS": "10.203.0.2;10.203.0.3"}
    assert PROFILES_ENV not in setup_ros_env(env=dict(peers))
    inherited = setup_ros_env(env={"ROS_DOMAIN_ID": "17"})[PROFILES_ENV]
    assert PROFILES_ENV not in setup_ros_env(env={**peers, PROFILES_ENV: inherited})


def test_participants_past_one_domains_ports_may_take_the_next_domains_which_their_launch_claims():
    # Fast DDS's default of 100 port tries left the 102nd process of a domain without a discovery port.
    builtin = _profile(setup_ros_env(env={"ROS_DOMAIN_ID": "17"})).find("p:participant/p:rtps/p:builtin", NS)
    assert int(builtin.find("p:mutation_tries", NS).text) == 2 * ros_env.PARTICIPANT_IDS
    env = setup_ros_env(fresh_domain=True, env={}, participants=130)
    domain = int(env["ROS_DOMAIN_ID"])
    assert ros_env._lock(domain) is None and ros_env._lock(domain + 1) is None  # both held by this process
    assert domain + 1 in ros_env.CLAIMABLE and ros_env.DEFAULT_DOMAIN_ID not in (domain, domain + 1)
