"""Every bad input of runtime/input_cases.py is refused or warned with a message that names the file and the
key, never a traceback; docs/inputs.md (keys, rules, the cases' table) is what `python -m spacecl.runtime.inputs` writes."""

from __future__ import annotations

import pytest

from spacecl.runtime import cli, inputs
from spacecl.runtime.input_cases import CASES, file_name, run


@pytest.mark.parametrize("case", CASES, ids=[f"{c.kind}: {c.what}" for c in CASES])
def test_bad_input_is_refused_or_warned_naming_file_and_key(case, tmp_path):
    outcome, message = run(case, tmp_path)
    assert outcome in ("refused", "warned"), f"{case.what}: accepted without a word"
    named = f"{file_name(case)}: {case.field}:" if case.field else f"{file_name(case)}: "
    assert message.startswith(named), f"{case.what}: {message!r} does not start with {named!r}"


def test_docs_inputs_md_is_current(capsys):
    assert inputs.main(["--check"]) == 0, capsys.readouterr().err


def test_spacecl_keys_prints_the_key_reference(capsys):
    assert cli.main(["keys"]) == 0
    printed = capsys.readouterr().out
    assert printed == "\n".join(inputs.keys_section()) + "\n"
    for key in ("`bodies[].rpy`", "`tip`", "`joints.<name>.position`", "### `[estimator]`", "`runs`"):
        assert key in printed
