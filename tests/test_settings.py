"""Settings: defaults, TWEEZERS_* environment, refusal of unsafe configurations."""

import argparse

import pytest
from pydantic import ValidationError

from server.cli.serve import register, settings_from_args
from server.settings import Settings, default_database_path, is_loopback, parse_address


@pytest.fixture(autouse=True)
def clean_env(monkeypatch, tmp_path):
    for name in list(__import__("os").environ):
        if name.startswith("TWEEZERS_"):
            monkeypatch.delenv(name)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))


def test_defaults_are_loopback_simulated_and_closed_to_browsers(tmp_path):
    s = Settings()
    assert s.host == "127.0.0.1" and s.port == 8000
    assert s.backend == "simulated"
    assert s.hardware_address == "127.0.0.1:5025"
    assert s.max_simulated_sessions == 4
    assert s.token is None and s.token_value() is None
    assert s.cors_origins == []
    assert s.stream_rate == 1000.0 and s.flush_interval <= 0.5
    assert s.database == tmp_path / "data" / "tweezers" / "tweezers.sqlite3"


def test_environment_sets_every_field(monkeypatch, tmp_path):
    monkeypatch.setenv("TWEEZERS_PORT", "9123")
    monkeypatch.setenv("TWEEZERS_DATABASE", str(tmp_path / "x.db"))
    monkeypatch.setenv("TWEEZERS_BACKEND", "hardware")
    monkeypatch.setenv("TWEEZERS_HARDWARE_ADDRESS", "10.0.0.7:6000")
    monkeypatch.setenv("TWEEZERS_MAX_SIMULATED_SESSIONS", "2")
    monkeypatch.setenv("TWEEZERS_VIEWER", "false")
    monkeypatch.setenv("TWEEZERS_CORS_ORIGINS", "http://a.example, https://b.example:8443")
    s = Settings()
    assert s.port == 9123 and s.database == tmp_path / "x.db"
    assert s.backend == "hardware" and s.hardware_host_port == ("10.0.0.7", 6000)
    assert s.max_simulated_sessions == 2 and s.viewer is False
    assert s.cors_origins == ["http://a.example", "https://b.example:8443"]


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "::", "example.org"])
def test_non_loopback_host_needs_a_token(host):
    with pytest.raises(ValidationError, match="token"):
        Settings(host=host)
    assert Settings(host=host, token="s3cret").token_value() == "s3cret"


def test_empty_token_counts_as_none(monkeypatch):
    monkeypatch.setenv("TWEEZERS_TOKEN", "")
    assert Settings().token is None
    monkeypatch.setenv("TWEEZERS_HOST", "0.0.0.0")
    with pytest.raises(ValidationError, match="token"):
        Settings()


def test_token_is_not_shown_in_repr():
    assert "s3cret" not in repr(Settings(token="s3cret"))


@pytest.mark.parametrize("origins", ["*", "http://*.example.org", "ftp://a.example"])
def test_wildcard_or_odd_cors_origins_are_refused(origins):
    with pytest.raises(ValidationError, match="cors_origins"):
        Settings(cors_origins=origins)


@pytest.mark.parametrize("bad", ["localhost", "host:", ":80", "h:99999", "h:x"])
def test_bad_hardware_address(bad):
    with pytest.raises(ValidationError, match="host:port"):
        Settings(hardware_address=bad)


def test_parse_address_and_loopback():
    assert parse_address("[::1]:5025") == ("::1", 5025)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.1.2.3")


def test_database_falls_back_to_working_directory(monkeypatch, tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("XDG_DATA_HOME", str(blocked))
    monkeypatch.chdir(tmp_path)
    assert default_database_path() == tmp_path / "tweezers.sqlite3"


def _serve_args(*argv):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["serve", *argv])


def test_serve_options_override_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("TWEEZERS_PORT", "9000")
    monkeypatch.setenv("TWEEZERS_VIEWER", "true")
    s = settings_from_args(_serve_args("--port", "9001", "--db", str(tmp_path / "a.db"),
                                       "--no-viewer"))
    assert s.port == 9001 and s.database == tmp_path / "a.db" and s.viewer is False
    assert settings_from_args(_serve_args()).port == 9000


def test_serve_refuses_public_host_without_token_with_a_clear_message():
    with pytest.raises(ValueError, match="set a token"):
        settings_from_args(_serve_args("--host", "0.0.0.0"))
    assert settings_from_args(_serve_args("--host", "0.0.0.0", "--token", "t")).host == "0.0.0.0"


def test_serve_refuses_a_database_it_cannot_write(tmp_path):
    from server.cli.serve import _check_database

    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="database: cannot create the folder"):
        _check_database(blocker / "sub" / "db.sqlite3")
    _check_database(tmp_path / "new" / "db.sqlite3")
    assert (tmp_path / "new").is_dir()


def test_bounds_have_sane_defaults_and_come_from_the_environment(monkeypatch):
    s = Settings()
    assert (s.max_device_seconds, s.max_rate_hz, s.max_samples) == (600.0, 20_000.0, 12_000_000)
    assert s.max_queued == 100 and s.max_body_bytes == 1_000_000
    limits = s.session_limits
    assert limits.max_device_seconds == 600.0 and limits.max_samples == 12_000_000
    monkeypatch.setenv("TWEEZERS_MAX_DEVICE_SECONDS", "60")
    monkeypatch.setenv("TWEEZERS_MAX_RATE_HZ", "5000")
    monkeypatch.setenv("TWEEZERS_MAX_QUEUED", "3")
    s = Settings()
    assert s.session_limits.max_device_seconds == 60 and s.session_limits.max_rate_hz == 5000
    assert s.max_queued == 3
    with pytest.raises(ValidationError, match="max_rate_hz"):
        Settings(max_rate_hz=1e9)


def test_host_names_default_to_this_machine_and_follow_the_setting(monkeypatch):
    names = Settings().host_names()
    assert {"localhost", "127.0.0.1", "::1", "testserver"} <= set(names)
    assert "lab-pc" not in names
    assert "10.1.2.3" in Settings(host="10.1.2.3", token="t").host_names()
    public = Settings(host="0.0.0.0", token="t").host_names()
    import socket

    assert socket.gethostname().lower() in public  # a wildcard bind: this machine's names
    monkeypatch.setenv("TWEEZERS_ALLOWED_HOSTS", "Lab-PC.example, [fd00::5]")
    assert Settings().host_names() == ["lab-pc.example", "fd00::5"]
    monkeypatch.setenv("TWEEZERS_ALLOWED_HOSTS", "*")
    assert Settings().host_names() is None


def test_the_bind_check_refuses_public_addresses_without_a_token():
    from server.main import UnsafeBind, check_bind

    check_bind(Settings(), [("127.0.0.1", 8000), ("::1", 8000)])
    with pytest.raises(UnsafeBind, match=r"0\.0\.0\.0:8000.*TWEEZERS_TOKEN"):
        check_bind(Settings(), [("127.0.0.1", 8080), ("0.0.0.0", 8000)])
    check_bind(Settings(token="t"), [("0.0.0.0", 8000)])
