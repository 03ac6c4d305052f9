"""The Jetson's power rails (lensd/devices/hostpower.py) against fake sysfs trees of both
layouts: the Nano's ina3221x iio files and the newer ina3221 hwmon ones. Not run on a Jetson."""
from __future__ import annotations

import pytest

from lensd.devices import hostpower


def nano_tree(root):
    """Jetson Nano (L4T 32): one ina3221x at 6-0040, three rails, power in mW."""
    d = root / "bus/i2c/drivers/ina3221x/6-0040/iio:device0"
    d.mkdir(parents=True)
    for i, (name, mw) in enumerate((("POM_5V_IN", 4612), ("POM_5V_GPU", 123), ("POM_5V_CPU", 1045))):
        (d / f"rail_name_{i}").write_text(name + "\n")
        (d / f"in_power{i}_input").write_text(f"{mw}\n")
        (d / f"in_current{i}_input").write_text("900\n")
        (d / f"in_voltage{i}_input").write_text("5080\n")
    return d


def orin_tree(root, with_class_link=True):
    """Orin (L4T 35): ina3221 hwmon at 1-0040, three labelled channels plus the shunt-sum
    channel in7 (no current, not a rail); also seen as class/hwmon/hwmon3."""
    d = root / "bus/i2c/drivers/ina3221/1-0040/hwmon/hwmon3"
    d.mkdir(parents=True)
    (d / "name").write_text("ina3221\n")
    for i, (name, mv, ma) in enumerate((("VDD_IN", 5032, 1240), ("VDD_CPU_GPU_CV", 5024, 310), ("VDD_SOC", 5028, 402)),
                                       start=1):
        (d / f"in{i}_label").write_text(name + "\n")
        (d / f"in{i}_input").write_text(f"{mv}\n")
        (d / f"curr{i}_input").write_text(f"{ma}\n")
    (d / "in7_input").write_text("12\n")
    (d / "in7_label").write_text("sum of shunt voltages\n")
    if with_class_link:
        (root / "class/hwmon").mkdir(parents=True)
        (root / "class/hwmon/hwmon3").symlink_to(d)
    return d


def test_nano_iio_layout(tmp_path):
    nano_tree(tmp_path)
    hp, what = hostpower.open_host_power(tmp_path)
    assert hp is not None and "3 rail(s) (iio)" in what
    r = hp.read()
    assert r.source == "host"
    assert r.tracks == pytest.approx({"POM_5V_IN": 4.612, "POM_5V_GPU": 0.123, "POM_5V_CPU": 1.045})


def test_orin_hwmon_layout_once_though_linked_twice(tmp_path):
    orin_tree(tmp_path)
    hp, what = hostpower.open_host_power(tmp_path)
    assert [r.name for r in hp.rails] == ["VDD_IN", "VDD_CPU_GPU_CV", "VDD_SOC"] and "(hwmon)" in what
    assert hp.read().tracks == pytest.approx({"VDD_IN": 5.032 * 1.240, "VDD_CPU_GPU_CV": 5.024 * 0.310,
                                              "VDD_SOC": 5.028 * 0.402})


def test_hwmon_found_by_class_name_and_unlabelled_channels(tmp_path):
    d = tmp_path / "class/hwmon/hwmon0"
    d.mkdir(parents=True)
    (d / "name").write_text("ina3221\n")
    (d / "in2_input").write_text("12000\n")
    (d / "curr2_input").write_text("500\n")
    other = tmp_path / "class/hwmon/hwmon1"
    other.mkdir()
    (other / "name").write_text("coretemp\n")
    (other / "in1_input").write_text("1\n")
    (other / "curr1_input").write_text("1\n")
    hp, _ = hostpower.open_host_power(tmp_path)
    assert hp.read().tracks == pytest.approx({"in2": 6.0})


def test_no_rails_is_a_reason_not_an_error(tmp_path):
    hp, why = hostpower.open_host_power(tmp_path)
    assert hp is None and "no INA3221 power rails" in why


def test_a_rail_that_fails_is_left_out_and_counted(tmp_path):
    d = nano_tree(tmp_path)
    hp, _ = hostpower.open_host_power(tmp_path)
    (d / "in_power1_input").unlink()
    (d / "in_power2_input").write_text("garbage\n")
    r = hp.read()
    assert list(r.tracks) == ["POM_5V_IN"] and hp.failures == {"POM_5V_GPU": 1, "POM_5V_CPU": 1}
    (d / "in_power0_input").unlink()
    assert hp.read() is None


def test_both_layouts_and_duplicate_names(tmp_path):
    nano_tree(tmp_path)
    d2 = tmp_path / "bus/i2c/drivers/ina3221x/6-0041/iio:device1"
    d2.mkdir(parents=True)
    (d2 / "rail_name_0").write_text("POM_5V_IN\n")
    (d2 / "in_power0_input").write_text("10\n")
    orin_tree(tmp_path, with_class_link=False)
    names = [r.name for r in hostpower.find_rails(tmp_path)]
    assert names == ["POM_5V_IN", "POM_5V_GPU", "POM_5V_CPU", "POM_5V_IN_2", "VDD_IN", "VDD_CPU_GPU_CV", "VDD_SOC"]
