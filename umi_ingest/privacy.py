"""Collector ids leave ingest only as keyed pseudonyms (``schemas/privacy_v1.md``).

Applied to a session's inputs before anything is written, so the MCAP metadata, the session.json
attachment and the catalog all see the same scrubbed document. With a secret, a raw id becomes
``pseudonym(raw_id, secret)``; an id that already is a pseudonym is kept; without a secret a raw id
is withheld (``WITHHELD``) rather than written in the clear, and a note says how to keep it.
"""

from __future__ import annotations

import json
from dataclasses import replace

from schemas.privacy import is_pseudonym, pseudonym
from schemas.problems import Problem
from umi_ingest.inputs import SessionInputs

WITHHELD = "withheld"


def scrub_collector(inputs: SessionInputs, secret: str | None) -> SessionInputs:
    raw = inputs.doc.get("collector_id")
    if not raw or is_pseudonym(raw) or raw == WITHHELD:
        return inputs
    if secret:
        value, note = pseudonym(raw, secret), None
    else:
        value = WITHHELD
        note = (
            "session.json collector_id is not a pseudonym and no pseudonym secret was given: it is "
            f"written as {WITHHELD!r} (pass --pseudonym-secret or set UMI_PSEUDONYM_SECRET to "
            "keep one stable pseudonym per collector)"
        )
    doc = {**inputs.doc, "collector_id": value}
    # The attachment is session.json as recorded, but for this one field.
    raw_doc = json.loads(inputs.session_json)
    raw_doc["collector_id"] = value
    session_json = (json.dumps(raw_doc, indent=2, ensure_ascii=False) + "\n").encode("utf-8")
    if note:
        notes = [
            *inputs.notes,
            Problem(str(inputs.root / "session.json"), "$.collector_id", "collector_id", note),
        ]
    else:
        notes = inputs.notes
    return replace(inputs, doc=doc, session_json=session_json, notes=notes)
