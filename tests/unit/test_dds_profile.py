"""node_support.dds_environment selects the nodes' Fast DDS profile (user data over UDPv4 on
127.0.0.1, no shared-memory port; docs/nodes.md "Transport") unless the user chose a profile of
their own, which then wins."""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET

from flexarm_msgs_cfg.dds_env import SOCKET_BUFFER_BYTES, socket_buffer_shortfall
from flexarm_msgs_cfg.node_support import (CWD_PROFILE, DDS_PROFILE, PROFILES_ENV,
                                           PUBLICATION_MODE_ENV, dds_environment)

NS = "{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}"


def test_the_nodes_environment_selects_the_profile(tmp_path):
    env = {}
    dds_environment(env, cwd=str(tmp_path))
    assert env[PROFILES_ENV] == DDS_PROFILE
    assert os.path.isabs(env[PROFILES_ENV]) and os.path.isfile(env[PROFILES_ENV])
    assert env[PUBLICATION_MODE_ENV] == "SYNCHRONOUS"


def test_the_profile_puts_user_data_on_loopback_udp_only():
    """The default participant profile gives exactly one default unicast locator, UDPv4 on
    127.0.0.1: with a locator given, no transport (shared memory included) adds its own, and
    nothing is announced on a non-loopback address."""
    root = ET.parse(DDS_PROFILE).getroot()
    defaults = [p for p in root.iter(NS + "participant")
                if p.get("is_default_profile") == "true"]
    assert len(defaults) == 1
    lists = list(defaults[0].iter(NS + "defaultUnicastLocatorList"))
    assert len(lists) == 1
    locators = list(lists[0])
    assert [child.tag for loc in locators for child in loc] == [NS + "udpv4"]
    assert locators[0].find(f"{NS}udpv4/{NS}address").text.strip() == "127.0.0.1"
    # nothing else that would add locators
    for tag in ("defaultMulticastLocatorList", "metatrafficUnicastLocatorList",
                "metatrafficMulticastLocatorList"):
        assert not list(root.iter(NS + tag)), tag


def test_the_profiles_one_transport_is_udp_on_loopback_with_large_buffers():
    """The profile's one transport is UDPv4 bound to 127.0.0.1, with the socket buffers
    `SOCKET_BUFFER_BYTES` (the default 208 KiB overflowed under load: dropped datagrams stall a
    reliable reader until they are repaired), Fast DDS's built-in ones off (rmw_fastrtps adds
    its own beside it; the nodes' receivers get these buffers: tests/ros/test_restarts.py)."""
    root = ET.parse(DDS_PROFILE).getroot()
    descriptors = list(root.iter(NS + "transport_descriptor"))
    assert len(descriptors) == 1
    d = descriptors[0]
    assert d.find(NS + "type").text.strip() == "UDPv4"
    assert [a.text.strip() for a in d.find(NS + "interfaceWhiteList")] == ["127.0.0.1"]
    for tag in ("sendBufferSize", "receiveBufferSize"):
        assert int(d.find(NS + tag).text) == SOCKET_BUFFER_BYTES, tag
    (rtps,) = [p.find(NS + "rtps") for p in root.iter(NS + "participant")]
    used = [t.text.strip() for t in rtps.find(NS + "userTransports")]
    assert used == [d.find(NS + "transport_id").text.strip()]
    assert rtps.find(NS + "useBuiltinTransports").text.strip() == "false"


def _limits(tmp_path, rmem, wmem):
    core = tmp_path / "net" / "core"
    core.mkdir(parents=True)
    (core / "rmem_max").write_text(f"{rmem}\n")
    (core / "wmem_max").write_text(f"{wmem}\n")
    return str(tmp_path)


def test_a_kernel_cap_below_the_profiles_buffers_is_one_warning_line(tmp_path):
    env = {PROFILES_ENV: DDS_PROFILE}
    line = socket_buffer_shortfall(env, _limits(tmp_path, 212992, SOCKET_BUFFER_BYTES))
    assert "\n" not in line
    assert "net.core.rmem_max = 212992" in line and "wmem_max =" not in line
    assert f"sysctl -w net.core.rmem_max={SOCKET_BUFFER_BYTES}" in line


def test_no_warning_when_the_kernel_allows_the_buffers_or_the_profile_is_the_users(tmp_path):
    enough = _limits(tmp_path, SOCKET_BUFFER_BYTES, 2 * SOCKET_BUFFER_BYTES)
    assert socket_buffer_shortfall({PROFILES_ENV: DDS_PROFILE}, enough) == ""
    low = _limits(tmp_path / "low", 1000, 1000)
    assert socket_buffer_shortfall({PROFILES_ENV: "/their/own.xml"}, low) == ""
    assert socket_buffer_shortfall({PROFILES_ENV: DDS_PROFILE}, str(tmp_path / "none")) == ""


def test_a_users_own_profile_is_kept(tmp_path):
    own = str(tmp_path / "mine.xml")
    env = {PROFILES_ENV: own}
    dds_environment(env, cwd=str(tmp_path))
    assert env[PROFILES_ENV] == own


def test_a_profile_in_the_working_directory_is_kept(tmp_path):
    """Fast DDS loads DEFAULT_FASTRTPS_PROFILES.xml from the working directory by itself when
    the variable is unset: that is the user's choice too, so the variable stays unset."""
    (tmp_path / CWD_PROFILE).write_text("<dds/>")
    env = {}
    dds_environment(env, cwd=str(tmp_path))
    assert PROFILES_ENV not in env


def test_an_empty_variable_gets_the_profile(tmp_path):
    """Fast DDS cannot load an empty file name (an XMLPARSER error, then its defaults)."""
    env = {PROFILES_ENV: ""}
    dds_environment(env, cwd=str(tmp_path))
    assert env[PROFILES_ENV] == DDS_PROFILE
