"""Suite-wide set-up: the tests, and every process they start, keep their temporary files in a
folder of the session's own (under pytest's basetemp), so whatever one leaves behind is gone with
the session's folder, not left in the machine's temp folder."""

from __future__ import annotations

import tempfile

import pytest


@pytest.fixture(scope="session", autouse=True)
def session_temp(tmp_path_factory):
    temp = tmp_path_factory.mktemp("temp")  # basetemp itself is made in the machine's temp folder
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TMPDIR", str(temp))
        mp.setattr(tempfile, "tempdir", None)  # read TMPDIR again
        yield temp
