"""Sensor files and the simulated sensors (issue 9): validation, channels, rates, noise, latency."""
import math

import numpy as np
import pytest
import yaml

from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import load_robot
from flexarm_msgs_cfg.sensor_config import SENSOR_DIR, SENSOR_FILES, load_sensors
from flexarm_plant.sensors import DelayLine, SensorModel

MODEL = load_robot()


def write(tmp_path, sensors: dict, name="s.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump({"sensors": sensors}))
    return p


def test_named_files_load():
    for name in SENSOR_FILES:
        cfg = load_sensors(name)
        assert cfg.channels(MODEL)
    assert load_sensors("ideal").is_exact_state
    assert not load_sensors("realistic").is_exact_state


def test_channel_rows_are_the_mode_data():
    """w_i(l_i) = sum_j phi_ije delta_ij; the tip gyro of link 2 sees theta1' + w1'(l1)' +
    theta2' + w2'(l2)' (link 2 sits on link 1's tip tangent)."""
    ch = {c.name: c for c in load_sensors("realistic").channels(MODEL)}
    x = np.arange(1.0, 13.0)
    L1, L2 = MODEL.link1, MODEL.link2
    assert ch["joint2_encoder"].c @ x == x[1]
    assert ch["link1_tip_deflection"].c @ x == pytest.approx(L1.phi_e[0] * x[2] + L1.phi_e[1] * x[3])
    assert ch["link2_tip_deflection"].c @ x == pytest.approx(L2.phi_e[0] * x[4] + L2.phi_e[1] * x[5])
    tip1_rate = x[6] + L1.dphi_e[0] * x[8] + L1.dphi_e[1] * x[9]
    assert ch["link1_tip_gyro"].c @ x == pytest.approx(tip1_rate)
    assert ch["link2_tip_gyro"].c @ x == pytest.approx(
        tip1_rate + x[7] + L2.dphi_e[0] * x[10] + L2.dphi_e[1] * x[11])


def test_units_are_honoured(tmp_path):
    p = write(tmp_path, {"tip_gyros": {"rate": {"value": 2, "unit": "kHz"},
                                      "noise_density": {"value": 0.01, "unit": "deg/s/sqrt(Hz)"},
                                      "latency": {"value": 500, "unit": "us"},
                                      "bias": {"value": [1.0, -1.0], "unit": "deg/h"}},
                         "encoders": {"rate": 1000, "resolution": {"value": 12, "unit": "bit"}}})
    ch = {c.name: c for c in load_sensors(p).channels(MODEL)}
    g = ch["link1_tip_gyro"]
    assert g.rate_hz == 2000 and g.latency == pytest.approx(5e-4)
    assert g.noise == pytest.approx(0.01 * math.pi / 180 * math.sqrt(1000))   # bandwidth rate/2
    assert ch["link2_tip_gyro"].bias == pytest.approx(-math.pi / 180 / 3600)
    assert ch["joint1_encoder"].quantum == pytest.approx(2 * math.pi / 4096)


@pytest.mark.parametrize("sensors, key, value", [
    ({"encoders": {"rate": 1000, "colour": "red"}}, "sensors.encoders.colour", "unknown key"),
    ({"encoders": {"rate": {"value": 1, "unit": "m"}}}, "sensors.encoders.rate.unit", "'m'"),
    ({"tip_deflection": {"rate": 1000, "noise": {"value": 1, "unit": "deg"}}},
     "sensors.tip_deflection.noise.unit", "'deg'"),
    ({"tip_gyros": {"rate": 1000, "noise": -1.0}}, "sensors.tip_gyros.noise", "-1.0"),
    ({"tip_gyros": {"rate": 0}}, "sensors.tip_gyros.rate", "0"),
    ({"encoders": {"rate": 1000, "joints": [3]}}, "sensors.encoders.joints", "[3]"),
    ({"encoders": {"rate": 1000, "resolution": 12.5}}, "sensors.encoders.resolution", "12.5"),
    ({"tip_slope": {"rate": 1000, "noise": [1e-5, 1e-5, 1e-5]}}, "sensors.tip_slope.noise", "1e-05"),
    ({"tip_gyros": {"rate": 1000, "offset": 0.1}}, "sensors.tip_gyros.offset", "bias"),
    ({"encoders": {"rate": 1000, "latency": 0.1}, "estimator": {"history": 0.05}},
     "sensors.estimator.history", "0.05"),
    ({}, "sensors", "no sensor group"),
    ({"encoders": {"rate": 10 ** 400}}, "sensors.encoders.rate", "must be finite"),
    ({"encoders": {"rate": 1000}, "estimator": {"modal_accel_noise": {"value": 1, "unit": "m"}}},
     "sensors.estimator.modal_accel_noise.unit", "'m'"),
])
def test_bad_files_are_refused_in_one_line(tmp_path, sensors, key, value):
    p = write(tmp_path, sensors, "bad_sensors.yaml")
    with pytest.raises(ParameterError) as e:
        load_sensors(p)
    msg = str(e.value)
    assert "\n" not in msg and "bad_sensors.yaml" in msg and key in msg and value in msg


def test_sampling_rates_latency_and_seed():
    """Each group at its own rate (read at the first loop sample at or after its nominal time),
    stamped when read, arriving a fixed latency later; the same seed repeats the run."""
    cfg = load_sensors("realistic")

    def run(seed=None):
        sm = SensorModel(cfg, MODEL, seed)
        sm.reset(0)
        x = np.zeros(12)
        out = []
        for k in range(10000):                   # 1 s at 10 kHz
            out += sm.sample(k * 100_000, x)
        return out
    samples = run()
    count = {g: sum(s.group == g for s in samples) for g in ("encoders", "tip_deflection", "tip_gyros")}
    assert count == {"encoders": 4000, "tip_deflection": 1000, "tip_gyros": 1600}
    lat = {c.group: c.latency_ns for c in cfg.channels(MODEL)}
    assert all(s.arrival_ns - s.stamp_ns == lat[s.group] for s in samples)
    again = run()
    assert all(np.array_equal(a.values, b.values) for a, b in zip(samples, again))
    other = run(seed=cfg.seed + 1)
    assert not all(np.array_equal(a.values, b.values) for a, b in zip(samples, other)
                   if a.group == "tip_gyros")


def test_noise_bias_and_quantization_statistics():
    cfg = load_sensors("realistic")
    sm = SensorModel(cfg, MODEL)
    rng = np.random.default_rng(3)
    err = {c.name: [] for c in sm.channels}
    for k in range(4000):
        x = rng.normal(0, [0.5] * 2 + [0.01] * 4 + [0.5] * 2 + [0.1] * 4)
        for s in sm.sample(k * 1_000_000, x):
            for ch, y in zip(s.channels, s.values):
                c = sm.channels[ch]
                if c.quantum:
                    assert abs(y / c.quantum - round(y / c.quantum)) < 1e-6   # on the grid
                err[c.name].append(y - c.c @ x - c.offset)
    for c in sm.channels:
        e = np.array(err[c.name])
        assert e.mean() == pytest.approx(c.bias, abs=4 * math.sqrt(c.variance / e.size) + 1e-12)
        assert e.std() == pytest.approx(math.sqrt(c.variance), rel=0.08)


def test_delay_line_releases_at_arrival():
    cfg = load_sensors("realistic")
    sm = SensorModel(cfg, MODEL)
    d = DelayLine()
    d.push(sm.sample(0, np.zeros(12)))
    assert d.pop_arrived(0) == []
    got = d.pop_arrived(250_000)
    assert [s.group for s in got] == ["encoders"]
    assert {s.group for s in d.pop_arrived(1_000_000)} == {"tip_deflection", "tip_gyros"}
    assert len(d) == 0


def test_sensor_dir_has_the_named_files():
    assert {p.stem for p in SENSOR_DIR.glob("*.yaml")} >= set(SENSOR_FILES)
