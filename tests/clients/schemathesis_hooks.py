"""Schemathesis hooks for schemathesis_run.py: point generated execute requests at the capture
the test stored, so that they reach the queue and the stateful phase follows real jobs.

Only a body of the stored-capture form is changed (`capture` given, none of `image`, `psd`,
`calibration`, `meta`): its `capture` string becomes the stored id (for four bodies in five,
so unknown ids are still sent too). A body stays valid against the schema it was generated
from; a plain dictionary binding of `inputs.capture` would also add `capture` to bodies of the
other form, which the schema forbids.
"""

import os
import zlib

import schemathesis

GIVEN = ("image", "psd", "calibration", "meta")


@schemathesis.hook
def map_body(context, body):
    capture = os.environ.get("SVDEBLUR_STORED_CAPTURE")
    inputs = body.get("inputs") if isinstance(body, dict) else None
    if not capture or not isinstance(inputs, dict):
        return body
    stored_form = isinstance(inputs.get("capture"), str) and all(
        inputs.get(k) is None for k in GIVEN
    )
    if stored_form and zlib.crc32(inputs["capture"].encode("utf-8", "replace")) % 5 != 0:
        inputs["capture"] = capture
    return body
