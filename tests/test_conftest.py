"""The suite's own settings (conftest.py): the tests it schedules first exist and are single
tests (a grouped test goes with its group, so ordering it would do nothing), and the suite's
collection puts them first, longest first."""

import ast
from pathlib import Path

import conftest

TESTS = Path(__file__).resolve().parent


def _test_functions() -> dict[str, list[str]]:
    """``{test name: its fixture arguments}`` for every test function of the suite."""
    found = {}
    for path in TESTS.glob("test_*.py"):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                found[node.name] = [a.arg for a in node.args.args]
    return found


def test_long_single_tests_exist_and_share_no_fixture():
    functions = _test_functions()
    assert len(conftest.LONG_SINGLE_TESTS) >= 3
    for name in conftest.LONG_SINGLE_TESTS:
        assert name in functions, f"{name} is no test of the suite (renamed?)"
        shared = set(functions[name]) & set(conftest.SHARED_FIXTURES)
        assert not shared, f"{name} uses {shared}: it runs with that group, not first"


def test_collection_puts_the_long_single_tests_first(request):
    names = [item.originalname for item in request.session.items]
    long_tests = [n for n in conftest.LONG_SINGLE_TESTS if n in names]
    assert names[: len(long_tests)] == long_tests  # first, in the listed order
    if "test_long_single_tests_exist_and_share_no_fixture" in names:  # the rest as collected
        assert names.index("test_long_single_tests_exist_and_share_no_fixture") < names.index(
            "test_collection_puts_the_long_single_tests_first"
        )
