from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from edge.cli import app
from edge.config import config_from_dict, fieldbus_settings
from edge.fieldbus.factory import build_endpoints, sim_config
from edge.fieldbus.gpio import GpioInputs
from edge.fieldbus.modbus_client import ModbusClient
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.opcua_server import OpcUaServer
from edge.fieldbus.process import ProcessEndpoint
from edge.fieldbus.threaded import ThreadedEndpoint, unwrap


def test_endpoints_follow_config() -> None:
    cfg = config_from_dict({"modbus": {"mode": "client"}, "opcua": {"enabled": False}})
    kinds = [type(e) for e in build_endpoints(fieldbus_settings(cfg))]
    assert kinds == [ModbusClient, GpioInputs]
    cfg = config_from_dict({"opcua": {"isolation": "process"}, "gpio": {"arrival": None, "estop_aux": None,
                            "guard": None, "home": None}})  # fmt: skip
    built = build_endpoints(fieldbus_settings(cfg))
    assert [type(e) for e in built] == [ModbusServer, ProcessEndpoint], "OPC UA away from the PLC's loop"
    assert isinstance(built[1], ProcessEndpoint) and built[1].builder.endswith(":OpcUaServer")
    assert built[1].kwargs["cfg"] == cfg.opcua and built[1].name == "opcua"
    cfg = config_from_dict({"gpio": {"arrival": None, "estop_aux": None, "guard": None, "home": None}})
    built = build_endpoints(fieldbus_settings(cfg))
    assert [type(unwrap(e)) for e in built] == [ModbusServer, OpcUaServer]
    assert isinstance(built[1], ThreadedEndpoint), "by default on a loop and thread of its own"
    cfg = config_from_dict({"modbus": {"mode": "off"}, "opcua": {"enabled": False}, "gpio": {"home": None,
                            "arrival": None, "estop_aux": None, "guard": None}})  # fmt: skip
    assert build_endpoints(fieldbus_settings(cfg)) == []


def test_sim_config_is_loopback_mock_pins_and_permissive_only_there() -> None:
    cfg = config_from_dict({"modbus": {"bind_host": "0.0.0.0"}, "opcua": {"bind_host": "0.0.0.0"}})
    sim = sim_config(fieldbus_settings(cfg))
    assert (sim.modbus.bind_host, sim.opcua.bind_host) == ("127.0.0.1", "127.0.0.1")
    assert sim.opcua.allow_none_policy and sim.opcua.auto_trust_clients
    assert sim.gpio.pin_factory == "mock"
    assert not cfg.opcua.allow_none_policy and not cfg.opcua.auto_trust_clients, (
        "the real config is untouched"
    )


def test_serve_starts_configured_endpoints(tmp_path: Path) -> None:
    conf = tmp_path / "station.toml"
    conf.write_text(f'[station]\nstate_dir = "{tmp_path}"\n[opcua]\nenabled = false\n', encoding="utf-8")
    out = CliRunner().invoke(
        app, ["fieldbus", "serve", "--sim", "-c", str(conf), "--modbus-port", "0", "--seconds", "0.2"]
    )
    assert out.exit_code == 0, out.output
    assert "started: <ModbusServer 127.0.0.1:" in out.output
    assert "started: <GpioInputs arrival=off" in out.output


def test_serve_reports_bad_config_without_traceback(tmp_path: Path) -> None:
    conf = tmp_path / "station.toml"
    conf.write_text('[modbus]\nbind_host = "everywhere"\n', encoding="utf-8")
    out = CliRunner().invoke(app, ["fieldbus", "serve", "-c", str(conf), "--seconds", "0"])
    assert out.exit_code == 2
    assert "modbus.bind_host = 'everywhere'" in out.output
    assert "Traceback" not in out.output


def test_hash_password_and_trust_commands(tmp_path: Path) -> None:
    out = CliRunner().invoke(app, ["opcua", "hash-password", "--stdin"], input="pw\n")
    assert out.exit_code == 0 and out.output.startswith("scrypt$16384$8$1$")
    out = CliRunner().invoke(app, ["opcua", "hash-password", "--stdin"], input="\n")
    assert out.exit_code == 2 and "error: password must not be empty" in out.output
    bogus = tmp_path / "not-a-cert.der"
    bogus.write_bytes(b"\x00\x01garbage")
    out = CliRunner().invoke(app, ["opcua", "trust", str(bogus)])
    assert out.exit_code == 2
    assert "not-a-cert.der: not an X.509 certificate in DER or PEM form" in out.output


def test_fieldbus_doc_config_examples_validate() -> None:
    import tomllib

    from edge.fieldbus.passwords import hash_password

    doc = (Path(__file__).resolve().parents[2] / "docs" / "fieldbus.md").read_text(encoding="utf-8")
    merged: dict[str, dict[str, object]] = {}
    for block in doc.split("```toml")[1:]:
        text = block.split("```")[0].replace("scrypt$16384$8$1$...", hash_password("x", n=2**10))
        for section, values in tomllib.loads(text).items():
            merged.setdefault(section, {}).update(values)
    cfg = config_from_dict(merged)
    assert cfg.modbus.client.plc_host == "10.20.0.15"
    assert cfg.gpio.home is not None and cfg.gpio.home.active_high is True
