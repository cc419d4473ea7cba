"""The console's users, password hashes, login sessions and throttle (services.console.auth)."""

from __future__ import annotations

import json
import stat

import pytest

from services.console.auth import (
    ADMIN,
    PHYSIO,
    AuthError,
    Sessions,
    Throttle,
    User,
    UserStore,
    hash_password,
    verify_password,
)


def test_password_hash_is_salted_scrypt_and_verifies_only_the_password() -> None:
    a, b = hash_password("correct horse"), hash_password("correct horse")
    assert a.startswith("scrypt$16384$8$1$") and a != b  # a fresh salt each time
    assert verify_password("correct horse", a) and verify_password("correct horse", b)
    assert not verify_password("correct hors", a)
    assert not verify_password("correct horse", "md5$abc")
    assert not verify_password("correct horse", "garbage")


def test_store_saves_hashes_only_mode_0600_and_reloads(tmp_path) -> None:
    path = tmp_path / "users.json"
    store = UserStore(path)
    assert len(store) == 0
    store.add("anna", "physio-pass-1", role=PHYSIO)
    store.add("bob", "admin-pass-12", role=ADMIN)
    text = path.read_text()
    assert "physio-pass-1" not in text and "admin-pass-12" not in text
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    again = UserStore(path)
    assert again.names() == ["anna", "bob"]
    assert again.check("anna", "physio-pass-1") == User("anna", PHYSIO)
    assert again.check("anna", "admin-pass-12") is None
    assert again.check("nobody", "physio-pass-1") is None
    again.remove("anna")
    assert UserStore(path).names() == ["bob"]
    assert json.loads(path.read_text())["users"][0]["role"] == ADMIN


def test_store_refuses_bad_names_roles_and_short_passwords(tmp_path) -> None:
    store = UserStore(tmp_path / "u.json")
    with pytest.raises(AuthError, match="user name"):
        store.add("anna smith", "long-enough", role=PHYSIO)
    with pytest.raises(AuthError, match="role 'nurse'"):
        store.add("anna", "long-enough", role="nurse")
    with pytest.raises(AuthError, match="at least 8"):
        store.add("anna", "short", role=PHYSIO)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(AuthError, match="not readable"):
        UserStore(tmp_path / "bad.json")


def test_roles_physiotherapist_works_at_beds_admin_also_assigns() -> None:
    physio, admin = User("a", PHYSIO), User("b", ADMIN)
    for action in ("calibrate", "session", "patient", "reports"):
        assert physio.may(action) and admin.may(action)
    assert not physio.may("assign") and admin.may("assign")
    assert not User("c", "nurse").may("calibrate")


def test_sessions_expire_when_idle_and_at_the_latest_after_max() -> None:
    s = Sessions(idle_s=10.0, max_s=25.0)
    user = User("anna", PHYSIO)
    t = s.create(user, now_s=100.0)
    assert len(t) >= 40
    assert s.get(t, now_s=109.0) == user  # use resets the idle time
    assert s.get(t, now_s=118.0) == user
    assert s.get(t, now_s=126.0) is None  # 26 s after login: past max
    t2 = s.create(user, now_s=200.0)
    assert s.get(t2, now_s=210.5) is None  # idle 10.5 s
    t3 = s.create(user, now_s=300.0)
    s.drop(t3)
    assert s.get(t3, now_s=300.0) is None
    assert s.get(None, now_s=300.0) is None and s.get("forged", now_s=300.0) is None


def test_throttle_blocks_a_name_after_five_failures_for_a_minute() -> None:
    th = Throttle(attempts=5, window_s=60.0)
    for i in range(5):
        assert not th.blocked("anna", now_s=float(i))
        th.failed("anna", now_s=float(i))
    assert th.blocked("anna", now_s=10.0)
    assert not th.blocked("bob", now_s=10.0)
    assert not th.blocked("anna", now_s=65.0)  # the first failures left the window
    th.failed("anna", now_s=66.0)
    th.succeeded("anna")
    assert not th.blocked("anna", now_s=66.0)
