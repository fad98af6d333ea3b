"""server.settings and server.metrics: precedence, failures that name the key, the text format."""

from __future__ import annotations

from pathlib import Path

import pytest

from formats.protocol import valid_sensor_name
from server.metrics import Metrics, labels
from server.settings import Settings, parse_host_port, resolve


def test_precedence_defaults_config_env_flags(tmp_path):
    config = tmp_path / "movin.toml"
    config.write_text('port = 9000\nhost = "0.0.0.0"\nclient_queue = 3\n')
    env = {"MOVIN_PORT": "9100", "MOVIN_TOKEN": "s3cret", "MOVIN_DATA_DIR": str(tmp_path / "d")}
    s = resolve(config=str(config), environ=env, port=9200, host=None)
    assert s.port == 9200  # flag beats env beats config
    assert s.host == "0.0.0.0"  # config (the flag was not given)
    assert s.client_queue == 3 and s.token == "s3cret"
    assert s.data_dir == tmp_path / "d" and s.calibration_dir == tmp_path / "d" / "calibrations"
    assert resolve(environ={}).host == "127.0.0.1"


def test_config_path_from_the_environment(tmp_path):
    config = tmp_path / "m.json"
    config.write_text('{"port": 8123}')
    assert resolve(environ={"MOVIN_CONFIG": str(config)}).port == 8123


def test_unknown_config_key_fails_naming_it(tmp_path):
    config = tmp_path / "movin.toml"
    config.write_text("prot = 9000\n")
    with pytest.raises(ValueError, match="unknown keys \\['prot'\\]"):
        resolve(config=str(config), environ={})


def test_bad_values_fail_naming_key_and_value(tmp_path):
    with pytest.raises(ValueError, match="port = 'abc'"):
        resolve(environ={"MOVIN_PORT": "abc"})
    with pytest.raises(ValueError, match="port must be 0..65535, got 70000"):
        Settings(port=70000)
    with pytest.raises(ValueError, match="source must be"):
        Settings(source="camera:0")
    with pytest.raises(ValueError, match="token is set but empty"):
        resolve(environ={"MOVIN_TOKEN": ""})
    with pytest.raises(ValueError, match="cannot read config file"):
        resolve(config=str(tmp_path / "missing.toml"), environ={})


def test_default_data_dir_is_under_the_user_share(monkeypatch, tmp_path):
    monkeypatch.delenv("XDG_DATA_HOME", raising=False)
    assert Settings().data_dir == Path.home() / ".local" / "share" / "movin"
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert Settings().data_dir == tmp_path / "movin"


def test_host_port_and_sensor_names():
    assert parse_host_port("10.0.0.2:39540", default_port=39539) == ("10.0.0.2", 39540)
    assert parse_host_port("box", default_port=39539) == ("box", 39539)
    with pytest.raises(ValueError, match="not a number"):
        parse_host_port("box:port", default_port=1)
    assert valid_sensor_name("lidar-0.front_1")
    for bad in ("", ".hidden", "a/b", "x" * 65, "sp ace"):
        assert not valid_sensor_name(bad)


def test_metrics_text_format():
    m = Metrics()
    m.inc("movin_frames_in_total", labels(sensor="x"), 3)
    m.observe("movin_stage_latency_seconds", labels(sensor="x", stage="total"), 0.004)
    m.observe("movin_stage_latency_seconds", labels(sensor="x", stage="total"), 2.0)
    m.add_collector(lambda: [("movin_clients", labels(sensor="x", kind="pose"), 2)])
    text = m.render()
    assert "# TYPE movin_frames_in_total counter" in text
    assert 'movin_frames_in_total{sensor="x"} 3' in text
    assert 'movin_stage_latency_seconds_bucket{sensor="x",stage="total",le="0.005"} 1' in text
    assert 'movin_stage_latency_seconds_bucket{sensor="x",stage="total",le="+Inf"} 2' in text
    assert 'movin_stage_latency_seconds_count{sensor="x",stage="total"} 2' in text
    assert 'movin_clients{kind="pose",sensor="x"} 2' in text
    with pytest.raises(KeyError, match="not a declared counter"):
        m.inc("movin_nope_total")


def test_smoothing_switch_from_env_config_and_flag(tmp_path):
    assert resolve(environ={}).smoothing is True
    assert resolve(environ={"MOVIN_SMOOTHING": "false"}).smoothing is False
    config = tmp_path / "movin.toml"
    config.write_text("smoothing = false\n")
    assert resolve(config=str(config), environ={}).smoothing is False
    assert resolve(environ={}, smoothing=False).smoothing is False  # --no-smoothing
    with pytest.raises(ValueError, match="smoothing = 'maybe'"):
        resolve(environ={"MOVIN_SMOOTHING": "maybe"})
