"""The suite's own settings (conftest.py): the tests it schedules first exist and are single
tests (a grouped test goes with its group, so ordering it would do nothing), and the suite's
collection puts them first, longest first."""

import ast
from pathlib import Path

import conftest

TESTS = Path(__file__).resolve().parent


def _test_names() -> set[str]:
    """The name of every test function in the suite's files (collected or not)."""
    return {
        node.name
        for path in TESTS.glob("test_*.py")
        for node in ast.parse(path.read_text()).body
        if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")
    }


def test_long_single_tests_exist_and_are_in_no_group(request):
    names = _test_names()
    assert len(conftest.LONG_SINGLE_TESTS) >= 3
    for name in conftest.LONG_SINGLE_TESTS:
        assert name in names, f"{name} is no test of the suite (renamed?)"
    # conftest's own grouping (it follows fixtures through other fixtures): a grouped test
    # runs with its group, so putting it first would do nothing
    for item in request.session.items:
        if getattr(item, "originalname", "") in conftest.LONG_SINGLE_TESTS:
            group = item.get_closest_marker("xdist_group")
            assert group is None, f"{item.name} is in group {group.args}: it runs with it"


def test_collection_puts_the_long_single_tests_first(request):
    names = [item.originalname for item in request.session.items]
    long_tests = [n for n in conftest.LONG_SINGLE_TESTS if n in names]
    assert names[: len(long_tests)] == long_tests  # first, in the listed order
    if "test_long_single_tests_exist_and_are_in_no_group" in names:  # the rest as collected
        assert names.index("test_long_single_tests_exist_and_are_in_no_group") < names.index(
            "test_collection_puts_the_long_single_tests_first"
        )
