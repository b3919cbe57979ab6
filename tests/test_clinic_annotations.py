"""Annotations on the hand over the clinic's real HTTPS API, on SQLite and PostgreSQL: pinned,
listed, edited, deleted, each audited; a save on a stale copy is refused 409 with the stored
one beside it and changes nothing; a clinician the patient is not shared with gets 404 for
every route, one it is shared with sees and edits them; the note is sealed at rest."""

from __future__ import annotations

import sqlalchemy as sa

from test_clinic_server import Browser, add_clinician, browser_session, new_visit, run
from vrmi.clinic import access, audit, schema, visits
from vrmi.clinic.annotations import BODY

ANCHOR = {"triangle": 812, "bary": [0.2, 0.3, 0.5], "vertices": 778}
NOTE = "swelling over the PIP joint, tender"


def stored_recording(server, visit_id: str) -> str:
    with server.clinic.db.session() as s:
        v = s.get(schema.Visit, visit_id)
        return visits.add_recording(s, v, "recording", "upload", "k/1", "0" * 64, 10, actor="system").id


def test_pin_list_edit_stale_edit_delete_and_audit(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        vid = v["visit"]["id"]
        rid = stored_recording(server, vid)
        status, made = await b.call("POST", f"/api/visits/{vid}/annotations", {
            "anchor": ANCHOR, "colour": "#ff3366", "body": NOTE, "recording_id": rid,
            "t_us": 1_000_000, "t_end_us": 1_500_000})
        assert status == 201, made
        a = made["annotation"]
        assert a["anchor"] == ANCHOR and a["body"] == NOTE and a["recording_id"] == rid
        status, listed = await b.call("GET", f"/api/visits/{vid}/annotations")
        assert status == 200 and listed["annotations"] == [a]

        first = a["updated_at"]
        status, edited = await b.call("PATCH", f"/api/annotations/{a['id']}",
                                      {"updated_at": first, "body": "less swollen", "colour": "#00aa00"})
        assert status == 200, edited
        assert edited["annotation"]["body"] == "less swollen" and edited["annotation"]["updated_at"] != first
        # A second clinician's page still holds the first copy: its save is refused.
        status, stale = await b.call("PATCH", f"/api/annotations/{a['id']}",
                                     {"updated_at": first, "body": "my older text"})
        assert status == 409 and "changed by someone else" in stale["error"], stale
        assert stale["annotation"]["body"] == "less swollen"  # theirs, so the page can show both
        status, again = await b.call("DELETE", f"/api/annotations/{a['id']}", {"updated_at": first})
        assert status == 409
        status, listed = await b.call("GET", f"/api/visits/{vid}/annotations")
        assert listed["annotations"][0]["body"] == "less swollen"

        now = edited["annotation"]["updated_at"]
        status, gone = await b.call("DELETE", f"/api/annotations/{a['id']}", {"updated_at": now})
        assert status == 200 and gone == {"deleted": a["id"]}
        status, listed = await b.call("GET", f"/api/visits/{vid}/annotations")
        assert listed["annotations"] == []
        status, _ = await b.call("PATCH", f"/api/annotations/{a['id']}", {"updated_at": now, "body": "x"})
        assert status == 404

        with server.clinic.db.session() as s:
            row = s.get(schema.Annotation, a["id"])
            assert NOTE.encode() not in row.body_sealed and b"less" not in row.body_sealed
            assert server.clinic.sealer.open_text(row.body_sealed, BODY) == "less swollen"
            assert row.deleted_at is not None
            assert audit.verify(s).broken_at is None
            actions = list(s.scalars(sa.select(schema.AuditEvent.action).where(
                schema.AuditEvent.action.like("%annotation%")).order_by(schema.AuditEvent.seq)))
        assert [x for x in actions if x != "list_annotations"] == [
            "add_annotation", "edit_annotation", "edit_annotation_stale", "delete_annotation_stale",
            "delete_annotation", "open_annotation"]  # the last: the edit of a deleted one, refused

    run(tmp_path, database_url, body)


def test_bad_annotations_get_one_clear_error(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        vid = (await new_visit(b))["visit"]["id"]
        good = {"anchor": ANCHOR, "colour": "#ff3366", "body": NOTE}
        cases = [({"anchor": {"triangle": -1, "bary": [1, 0, 0]}}, "anchor.triangle"),
                 ({"anchor": {"triangle": 3, "bary": [0.5, 0.6, 0.2]}}, "anchor.bary"),
                 ({"anchor": {"triangle": 3, "bary": [1, 0, 0], "x": 1}}, "anchor: expected"),
                 ({"colour": "red"}, "colour"),
                 ({"body": "x" * 5000}, "body"),
                 ({"t_us": 10, "t_end_us": 5}, "time span"),
                 ({"recording_id": "R-nope"}, "no such recording")]
        for change, words in cases:
            status, answer = await b.call("POST", f"/api/visits/{vid}/annotations", {**good, **change})
            assert status == 400 and words in answer["error"], (change, answer)
        status, answer = await b.call("POST", f"/api/visits/{vid}/annotations", {"anchor": ANCHOR})
        assert status == 400 and "colour, body missing" in answer["error"]
        status, answer = await b.call("PATCH", "/api/annotations/1", {"body": "x"})
        assert status == 400 and "updated_at" in answer["error"]

    run(tmp_path, database_url, body)


def test_only_clinicians_who_may_see_the_patient_reach_its_annotations(tmp_path, database_url):
    async def body(server, ada):
        for name in ("ada", "bob", "cy"):
            add_clinician(server, name)
        assert await ada.sign_in("ada") == 200
        v = await new_visit(ada)
        vid, pid = v["visit"]["id"], v["visit"]["patient_id"]
        _, made = await ada.call("POST", f"/api/visits/{vid}/annotations",
                                 {"anchor": ANCHOR, "colour": "#ff3366", "body": NOTE})
        a = made["annotation"]
        with server.clinic.db.session() as s:
            owner = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "ada"))
            cy = s.scalar(sa.select(schema.Clinician.id).where(schema.Clinician.username == "cy"))
            access.share(s, owner, pid, cy)
        async with browser_session() as h1, browser_session() as h2:
            bob, cy_page = Browser(server, h1), Browser(server, h2)
            assert await bob.sign_in("bob") == 200 and await cy_page.sign_in("cy") == 200
            seen = {"updated_at": a["updated_at"], "body": "bob was here"}
            answers = [await bob.call("GET", f"/api/visits/{vid}/annotations"),
                       await bob.call("POST", f"/api/visits/{vid}/annotations", {**seen, "anchor": ANCHOR}),
                       await bob.call("PATCH", f"/api/annotations/{a['id']}", seen),
                       await bob.call("DELETE", f"/api/annotations/{a['id']}", seen)]
            assert [status for status, _ in answers] == [404] * 4
            assert answers[2][1]["error"] == f"annotation {a['id']}: not found"  # not the visit's id
            status, listed = await cy_page.call("GET", f"/api/visits/{vid}/annotations")
            assert status == 200 and [x["body"] for x in listed["annotations"]] == [NOTE]
            status, _ = await cy_page.call("PATCH", f"/api/annotations/{a['id']}",
                                           {"updated_at": a["updated_at"], "body": "seen too"})
            assert status == 200
            status, _ = await ada.call("POST", f"/api/visits/{vid}/annotations", {"anchor": ANCHOR})
            assert status == 400
        _, listed = await ada.call("GET", f"/api/visits/{vid}/annotations")
        assert [x["body"] for x in listed["annotations"]] == ["seen too"]
        with server.clinic.db.session() as s:
            denied = s.scalar(sa.select(sa.func.count()).select_from(schema.AuditEvent).where(
                schema.AuditEvent.outcome == "denied", schema.AuditEvent.visit_id == vid))
        assert denied >= 2  # bob's tries on the visit, kept for the patient's disclosure

    run(tmp_path, database_url, body)


def test_an_invitation_comes_with_its_qr_code(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        rows = v["qr"]
        assert len(rows) >= 25 and all(len(r) == len(rows) and set(r) <= {"0", "1"} for r in rows)
        assert rows[0][:7] == "1111111"  # a finder pattern's top edge
        status, again = await b.call("POST", f"/api/visits/{v['visit']['id']}/invite")
        assert status == 200 and again["qr"] != rows
        status, listed = await b.call("GET", f"/api/patients/{v['visit']['patient_id']}/visits")
        assert listed["visits"][0]["recording_list"] == []

    run(tmp_path, database_url, body)
