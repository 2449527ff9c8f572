"""The shipped secure Zenoh configs are loopback/TLS-only, default deny; ``zenoh_overrides`` errors are clear."""

from __future__ import annotations

import json
from pathlib import Path

import pydantic
import pytest
import zenoh


from e2e_rig import ROOT
from spray_hil.config import resolve_config, with_overrides
from spray_hil.errors import ConfigError
from spray_hil.runtime.telemetry import TelemetryConfig, zenoh_config

SECURE = ROOT / "configs" / "zenoh" / "secure"


def _get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


@pytest.mark.parametrize("name", ["controller", "telemetry"])
def test_shipped_secure_configs_are_loopback_tls_default_deny(name: str) -> None:
    config = zenoh.Config.from_file(str(SECURE / f"{name}.json5"))
    assert _get(config, "scouting/multicast/enabled") is False
    assert _get(config, "scouting/gossip/enabled") is False
    assert _get(config, "transport/link/protocols") == ["tls"]
    assert _get(config, "transport/link/tls/enable_mtls") is True
    endpoints = _get(config, "listen/endpoints") + _get(config, "connect/endpoints")  # type: ignore[operator]
    assert endpoints == ["tls/127.0.0.1:7447"]
    acl = _get(config, "access_control")
    assert isinstance(acl, dict)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(rule["permission"] == "allow" for rule in acl["rules"])
    # every subject is named by certificate, and every policy only refers to defined ids
    assert all({k for k, v in s.items() if v is not None} == {"id", "cert_common_names"} for s in acl["subjects"])
    rule_ids, subject_ids = {r["id"] for r in acl["rules"]}, {s["id"] for s in acl["subjects"]}
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= rule_ids and set(policy["subjects"]) <= subject_ids


def test_the_telemetry_role_is_never_granted_a_write() -> None:
    acl = _get(zenoh.Config.from_file(str(SECURE / "controller.json5")), "access_control")
    assert isinstance(acl, dict)
    rules = {r["id"]: r for r in acl["rules"]}
    granted = [(flow, msg) for policy in acl["policies"] for rid in policy["rules"]
               for flow in rules[rid]["flows"] for msg in rules[rid]["messages"]]
    # what the controller accepts FROM a viewer: subscriptions and queries, nothing that writes
    assert {msg for flow, msg in granted if flow == "ingress"} == {"declare_subscriber", "query"}


def test_overrides_apply_on_top_of_a_users_file() -> None:
    config = zenoh_config(config_file=SECURE / "controller.json5",
                          overrides={"listen/endpoints": ["tls/127.0.0.1:17999"],
                                     "transport/link/tls/root_ca_certificate": "/etc/spray-hil/ca.pem"})
    assert _get(config, "listen/endpoints") == ["tls/127.0.0.1:17999"]
    assert _get(config, "transport/link/tls/root_ca_certificate") == "/etc/spray-hil/ca.pem"
    assert _get(config, "scouting/multicast/enabled") is False  # the rest of the file stands


def test_bad_overrides_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"zenoh_overrides\['no/such/key'\]"):
        zenoh_config(overrides={"no/such/key": 1})
    with pytest.raises(ConfigError, match=r"zenoh_overrides\['listen/endpoints'\].*controller.json5"):
        zenoh_config(config_file=SECURE / "controller.json5", overrides={"listen/endpoints": "tls"})
    with pytest.raises(pydantic.ValidationError, match="not a '/'-separated Zenoh config path"):
        TelemetryConfig(zenoh_overrides={"listen endpoints": []})
    with pytest.raises(pydantic.ValidationError, match="not a JSON value"):
        TelemetryConfig(zenoh_overrides={"a/b": float("nan")})
    base = resolve_config("asr")
    with pytest.raises(ConfigError, match="hil.telemetry.zenoh_overrides"):
        with_overrides(base, {"hil": {"telemetry": {"zenoh_overrides": {"x y": 1}}}})
