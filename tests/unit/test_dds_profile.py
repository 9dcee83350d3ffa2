"""node_support.dds_environment selects the nodes' Fast DDS profile (user data over UDPv4 on
127.0.0.1, no shared-memory port; docs/nodes.md "Transport") unless the user chose a profile of
their own, which then wins."""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET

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
    # nothing else that would add locators or transports
    for tag in ("defaultMulticastLocatorList", "metatrafficUnicastLocatorList",
                "metatrafficMulticastLocatorList", "userTransports", "transport_descriptors"):
        assert not list(root.iter(NS + tag)), tag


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


def test_the_opt_in_shared_memory_profile_gives_no_locator():
    """config/fastdds_shm_profile.xml (docs/nodes.md, "The price of UDP"): one default
    participant profile and no locator or transport of its own, so Fast DDS's registered
    transports (shared memory first) make the locators, as without any profile."""
    shm = os.path.join(os.path.dirname(DDS_PROFILE), "fastdds_shm_profile.xml")
    root = ET.parse(shm).getroot()
    defaults = [p for p in root.iter(NS + "participant")
                if p.get("is_default_profile") == "true"]
    assert len(defaults) == 1
    for tag in ("defaultUnicastLocatorList", "defaultMulticastLocatorList",
                "metatrafficUnicastLocatorList", "metatrafficMulticastLocatorList",
                "userTransports", "transport_descriptors", "useBuiltinTransports"):
        assert not list(root.iter(NS + tag)), tag
    env = {PROFILES_ENV: shm}
    dds_environment(env)
    assert env[PROFILES_ENV] == shm            # the user's choice is kept
