"""The store's calibrations table: versions per device, the latest completed, migration."""

import sqlite3

from server.store import Store


def test_versions_count_per_device_and_the_latest_completed_is_used(tmp_path):
    store = Store(tmp_path / "t.sqlite3")
    try:
        a1 = store.create_calibration("a1", "simulated:seed-6", {"n": 1})
        b1 = store.create_calibration("b1", "hardware:h:1", {})
        a2 = store.create_calibration("a2", "simulated:seed-6", {"n": 2})
        assert (a1["version"], b1["version"], a2["version"]) == (1, 1, 2)
        assert a1["status"] == "running" and store.latest_calibration("simulated:seed-6") is None
        store.finish_calibration("a1", "completed", result={"hinge_stiffness": 3e-7})
        store.finish_calibration("a2", "failed", error="a sample is between the jaws")
        latest = store.latest_calibration("simulated:seed-6")
        assert latest["id"] == "a1" and latest["result"] == {"hinge_stiffness": 3e-7}
        store.finish_calibration("b1", "completed", result={}, flagged=True)
        assert store.get_calibration("b1")["flagged"] is True
        rows, total = store.list_calibrations("simulated:seed-6")
        assert total == 2 and [r["id"] for r in rows] == ["a2", "a1"]
        assert store.list_calibrations()[1] == 3
    finally:
        store.close()


def test_an_older_store_gains_the_table_and_keeps_its_sessions(tmp_path):
    path = tmp_path / "old.sqlite3"
    store = Store(path)
    store.create_session("s1", "kept", "simulated", {"seed": 1})
    store.close()
    conn = sqlite3.connect(path)  # a store written before calibrations existed
    conn.execute("DROP TABLE calibrations")
    conn.commit()
    conn.close()
    store = Store(path)
    try:
        assert store.get_session("s1")["name"] == "kept"
        assert store.create_calibration("c1", "simulated:nominal", {})["version"] == 1
    finally:
        store.close()


def test_a_calibration_left_running_by_a_crash_is_marked_interrupted(tmp_path):
    path = tmp_path / "t.sqlite3"
    store = Store(path)
    store.create_calibration("c1", "simulated:nominal", {})
    store.close()
    store = Store(path)
    try:
        row = store.get_calibration("c1")
        assert row["status"] == "interrupted" and "stopped" in row["error"]
        assert store.latest_calibration("simulated:nominal") is None
    finally:
        store.close()
