"""Clinicians' accounts on both backends: sign-in, its refusals and throttle, TOTP, web
sessions and their idle end, and what is (never) stored."""

from __future__ import annotations

import secrets
import statistics
import time
from datetime import timedelta

import pyotp
import pytest
import sqlalchemy as sa
from argon2 import PasswordHasher

from vrmi.clinic import accounts, audit
from vrmi.clinic.accounts import SessionExpired, SignInError, Throttle
from vrmi.clinic.schema import AuditEvent, Base, Clinician, SignInFailure, utcnow
from vrmi.clinic.vault import Sealer

PASSWORD = "plum orchard lantern 42"
HERE, THERE = "10.0.0.1", "10.0.0.2"
UNTHROTTLED = Throttle(per_account=10**6, per_address=10**6)


@pytest.fixture
def sealer() -> Sealer:
    return Sealer(secrets.token_bytes(32))


@pytest.fixture
def alice(database) -> Clinician:
    with database.session() as s:
        return accounts.add_clinician(s, "Alice", "Dr Alice", PASSWORD)


def sign_in(database, sealer, username="alice", password=PASSWORD, code=None, address=HERE,
            throttle=accounts.THROTTLE):
    with database.session() as s:
        return accounts.sign_in(s, username, password, code, address, sealer, throttle)


def refused(database, sealer, **kw) -> SignInError:
    with pytest.raises(SignInError) as e:
        sign_in(database, sealer, **kw)
    return e.value


def check(database, secret, idle_s=900.0) -> Clinician:
    with database.session() as s:
        return accounts.check_session(s, secret, idle_s)


def events(database) -> list[tuple[str, str, str]]:
    with database.session() as s:
        return [(e.actor, e.action, e.outcome)
                for e in s.scalars(sa.select(AuditEvent).order_by(AuditEvent.seq))]


def everything_stored(database) -> str:
    """Every row of every table, as text: what a copy of the database would give away."""
    with database.session() as s:
        return "\n".join(repr(tuple(row)) for t in Base.metadata.sorted_tables
                         for row in s.execute(sa.select(t)))


def test_a_right_password_opens_a_session_the_cookie_secret_finds(database, sealer, alice):
    secret, c = sign_in(database, sealer, username=" ALICE ")
    assert c.id == alice.id and len(secret) >= 43  # 32 random bytes, base64url
    assert check(database, secret).username == "alice"
    assert events(database)[-1] == (f"clinician:{alice.id}", "signin", "ok")
    with pytest.raises(SessionExpired):
        check(database, secret + "x")
    with pytest.raises(SessionExpired) as e:
        check(database, None)
    assert e.value.status == 401


def test_wrong_password_unknown_user_and_disabled_account_get_one_answer(database, sealer, alice):
    with database.session() as s:
        accounts.add_clinician(s, "bob", "Dr Bob", PASSWORD)
        accounts.disable(s, "bob", "system")
    answers = [refused(database, sealer, password="not the password at all"),
               refused(database, sealer, username="mallory-typed-this"),
               refused(database, sealer, username="bob")]
    assert {(e.status, str(e)) for e in answers} == {(401, accounts.SIGNIN_REFUSED)}
    assert "wrong username or password" in accounts.SIGNIN_REFUSED
    assert [e for e in events(database) if e[1] == "signin"] == [
        (f"clinician:{alice.id}", "signin", "failed"), ("anonymous", "signin", "failed"),
        (f"clinician:{alice.id + 1}", "signin", "failed")]
    assert "mallory" not in everything_stored(database)  # not kept, in the audit or elsewhere


def test_an_unknown_user_costs_the_same_time_as_a_wrong_password(database, sealer, alice):
    # argon2 at its defaults (tens of ms) is nearly all of a refusal; the two paths differ by
    # a row found or not (well under a millisecond). Skipping the dummy hash would make the
    # unknown user's refusal a few ms, under a tenth of the other: 25% catches that and
    # still allows a shared machine's noise, as the samples are interleaved.
    times: dict[str, list[float]] = {"unknown": [], "wrong": []}
    for i in range(9):
        for kind, name in (("unknown", f"nobody{i}"), ("wrong", "alice")):
            t0 = time.perf_counter()
            refused(database, sealer, username=name, password="wrong password here",
                    throttle=UNTHROTTLED)
            times[kind].append(time.perf_counter() - t0)
    unknown, wrong = (statistics.median(times[k]) * 1000 for k in ("unknown", "wrong"))
    print(f"\nrefusal median: unknown user {unknown:.1f} ms, wrong password {wrong:.1f} ms")
    assert abs(unknown - wrong) <= 0.25 * wrong


def test_sign_in_median_time(database, sealer):
    ms = accounts.median_sign_in_ms(database, sealer, rounds=7)
    print(f"\nsign-in median {ms:.1f} ms (argon2id, argon2-cffi defaults)")
    assert 1 < ms < 5000


def _totp(uri: str) -> pyotp.TOTP:
    return pyotp.parse_uri(uri)  # type: ignore[return-value]


def test_a_totp_code_is_needed_when_enrolled_and_is_used_once(database, sealer, alice):
    with database.session() as s:
        uri = accounts.enrol_totp(s, "alice", sealer)
    totp = _totp(uri)
    assert uri.startswith("otpauth://totp/vrmi:alice?") and "issuer=vrmi" in uri
    valid = {totp.at(time.time() + dt) for dt in (-30, 0, 30)}
    wrong = next(c for c in ("000000", "111111", "222222", "333333") if c not in valid)
    assert refused(database, sealer).status == 401  # no code
    assert refused(database, sealer, code=wrong).status == 401
    code = totp.now()
    secret, _ = sign_in(database, sealer, code=code[:3] + " " + code[3:])
    assert check(database, secret).id == alice.id
    assert str(refused(database, sealer, code=code)) == accounts.SIGNIN_REFUSED  # replayed
    assert totp.secret not in everything_stored(database)
    with database.session() as s:
        accounts.disable_totp(s, "alice")
    sign_in(database, sealer)
    outcomes = [e[2] for e in events(database) if e[1] == "signin"]
    assert outcomes == ["failed", "failed", "ok", "failed", "ok"]


def _age_failures(database, minutes: float) -> None:
    with database.session() as s:
        s.execute(sa.update(SignInFailure).values(at=utcnow() - timedelta(minutes=minutes)))


def test_five_failures_throttle_the_account_from_any_address_known_or_not(database, sealer, alice):
    for _ in range(5):
        refused(database, sealer, password="wrong password here")
    e = refused(database, sealer, address=THERE)  # the right password, elsewhere: still
    assert (e.status, str(e)) == (429, "too many attempts; wait 15 minutes")
    assert 14 * 60 < e.retry_after_s <= 15 * 60
    for _ in range(5):  # no such account: throttled all the same, so nothing tells it apart
        refused(database, sealer, username="nobody", password="wrong password here")
    e = refused(database, sealer, username="nobody")
    assert (e.status, str(e)) == (429, "too many attempts; wait 15 minutes")
    assert ("anonymous", "signin", "throttled") in events(database)
    _age_failures(database, 14.5)
    assert str(refused(database, sealer)) == "too many attempts; wait 1 minute"
    _age_failures(database, 16)
    sign_in(database, sealer)  # forgets alice's failures; the next failure drops old ones
    assert len(failures(database)) == 5
    refused(database, sealer, password="wrong password here")
    assert len(failures(database)) == 1


def failures(database) -> list[str]:
    with database.session() as s:
        return list(s.scalars(sa.select(SignInFailure.username)))


def test_an_address_is_throttled_without_locking_out_others(database, sealer, alice):
    with database.session() as s:
        accounts.add_clinician(s, "bob", "Dr Bob", PASSWORD)
    few = Throttle(per_account=5, per_address=8)
    for i in range(8):  # distinct usernames from one address: past the address's limit only
        refused(database, sealer, username=f"guess{i}", password="wrong password here",
                throttle=few)
    assert refused(database, sealer, throttle=few).status == 429  # alice, right password, HERE
    sign_in(database, sealer, address=THERE, throttle=few)
    for _ in range(5):  # bob locked from HERE does not lock alice out from THERE
        refused(database, sealer, username="bob", password="wrong password here",
                address="10.0.0.3", throttle=few)
    assert refused(database, sealer, username="bob", address=THERE, throttle=few).status == 429
    sign_in(database, sealer, address=THERE, throttle=few)
    assert accounts.THROTTLE == Throttle(per_account=5, per_address=20, window_s=900.0)


def test_a_session_ends_after_idle_time_and_each_use_slides_it(database, sealer, alice):
    secret, _ = sign_in(database, sealer)
    for _ in range(4):  # 1.2 s in all, each gap under the idle time
        time.sleep(0.3)
        check(database, secret, idle_s=0.6)
    time.sleep(0.8)
    with pytest.raises(SessionExpired):
        check(database, secret, idle_s=0.6)


def test_sign_out_ends_the_session(database, sealer, alice):
    secret, _ = sign_in(database, sealer)
    other, _ = sign_in(database, sealer)
    with database.session() as s:
        accounts.sign_out(s, secret)
        accounts.sign_out(s, secret)  # twice: nothing more happens
    with pytest.raises(SessionExpired):
        check(database, secret)
    assert check(database, other).id == alice.id
    assert events(database)[-1] == (f"clinician:{alice.id}", "signout", "ok")


def test_reset_and_disable_end_the_accounts_sessions(database, sealer, alice):
    first, second = sign_in(database, sealer)[0], sign_in(database, sealer)[0]
    new_password = "quiet harbour spindle 7"
    with database.session() as s:
        accounts.reset_password(s, "alice", new_password, "clinician:99")
    for secret in (first, second):
        with pytest.raises(SessionExpired):
            check(database, secret)
    assert refused(database, sealer).status == 401
    third, _ = sign_in(database, sealer, password=new_password)
    with database.session() as s:
        accounts.disable(s, "alice", "clinician:99")
    with pytest.raises(SessionExpired):
        check(database, third)
    assert refused(database, sealer, password=new_password).status == 401
    with database.session() as s:
        accounts.enable(s, "alice", "clinician:99")
    sign_in(database, sealer, password=new_password)


def test_no_secret_or_password_is_stored_in_the_clear(database, sealer, alice):
    secret, _ = sign_in(database, sealer)
    with database.session() as s:
        totp = _totp(accounts.enrol_totp(s, "alice", sealer))
    stored = everything_stored(database)
    assert accounts.session_hash(secret) in stored  # the rows are there, as hashes
    for clear in (secret, PASSWORD, totp.secret, accounts.csrf_token(secret)):
        assert clear not in stored


def test_every_step_is_audited_and_the_chain_verifies(database, sealer, alice):
    secret, _ = sign_in(database, sealer)
    refused(database, sealer, password="wrong password here")
    with database.session() as s:
        accounts.enrol_totp(s, "alice", sealer, actor="clinician:1")
        accounts.sign_out(s, secret)
        accounts.reset_password(s, "alice", "quiet harbour spindle 7", "system")
        accounts.disable(s, "alice", "system")
    assert [e[1:] for e in events(database)] == [
        ("clinician_add", "ok"), ("signin", "ok"), ("signin", "failed"), ("totp_enrol", "ok"),
        ("signout", "ok"), ("password_reset", "ok"), ("clinician_disable", "ok")]
    with database.session() as s:
        assert audit.verify(s) == audit.Verdict(7, None)
        assert {e.address for e in s.scalars(sa.select(AuditEvent))
                if e.action.startswith("sign")} == {HERE}


def test_bad_accounts_are_refused_in_plain_words(database, alice):
    cases = [(("bob", "Dr Bob", "short"), "too short: use at least 12 characters"),
             (("bob", "Dr Bob", "x" * 2000), "too long"),
             (("bob", "Dr Bob", "bob-is-my-password"), "must not contain the username"),
             (("b o b", "Dr Bob", PASSWORD), "username 'b o b': use 1 to 64 letters"),
             (("bob", " ", PASSWORD), "display name"),
             (("ALICE", "Dr Alice 2", PASSWORD), "username 'alice' is taken")]
    for (username, name, password), words in cases:
        with database.session() as s, pytest.raises(accounts.AccountError, match=words):
            accounts.add_clinician(s, username, name, password)
    with database.session() as s, pytest.raises(accounts.AccountError, match="role 'root'"):
        accounts.add_clinician(s, "bob", "Dr Bob", PASSWORD, role="root")
    with database.session() as s, pytest.raises(accounts.AccountError) as e:
        accounts.disable(s, "nobody", "system")
    assert (e.value.status, str(e.value)) == (404, "no clinician 'nobody'")
    with database.session() as s:
        assert [c.username for c in accounts.list_clinicians(s)] == ["alice"]


def test_a_hash_with_older_parameters_is_replaced_at_sign_in(database, sealer, alice):
    weak = PasswordHasher(time_cost=1, memory_cost=8192, parallelism=1).hash(PASSWORD)
    with database.session() as s:
        s.execute(sa.update(Clinician).values(password_hash=weak))
    sign_in(database, sealer)
    with database.session() as s:
        stored = s.scalar(sa.select(Clinician.password_hash))
    assert stored != weak and not PasswordHasher().check_needs_rehash(stored)
    sign_in(database, sealer)


def test_the_csrf_value_belongs_to_one_session(database, sealer, alice):
    first, second = sign_in(database, sealer)[0], sign_in(database, sealer)[0]
    token = accounts.csrf_token(first)
    assert token == accounts.csrf_token(first) and len(token) == 43
    assert accounts.check_csrf(first, token)
    assert not accounts.check_csrf(second, token)
    assert not accounts.check_csrf(first, None) and not accounts.check_csrf(first, "é" + token)
    assert accounts.COOKIE_NAME == "vrmi_session"
