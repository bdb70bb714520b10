"""The suite's xdist grouping (tests/conftest.py xdist_groups): the tests that need a common module
fixture of their file, directly or through other fixtures, share one group (the fixture is then
computed once, in one worker); tests linked only through other tests share it too; fixtures of
another file, of a conftest or of function scope link nothing; the real image sets form one group
across files. Checked on stand-in items built here, whose fixture closures are given."""
from types import SimpleNamespace

from tests.conftest import REAL_GROUP, xdist_groups


def _item(file, name, fixtures):
    """A stand-in test item: fixtures maps name -> (scope, baseid of the file or conftest folder
    that defines it)."""
    defs = {n: [SimpleNamespace(scope=scope, baseid=baseid)] for n, (scope, baseid) in fixtures.items()}
    return SimpleNamespace(nodeid=f"tests/{file}::{name}", fspath=f"/x/tests/{file}", fixturenames=list(fixtures),
                           _fixtureinfo=SimpleNamespace(name2fixturedefs=defs))


def test_groups_follow_shared_module_fixtures():
    a, b = "tests/test_a.py", "tests/test_b.py"
    mod = lambda base: ("module", base)          # noqa: E731
    items = [
        _item("test_a.py", "t1", {"m1": mod(a), "tmp_path": ("function", "")}),
        _item("test_a.py", "t2", {"m2": mod(a)}),
        _item("test_a.py", "t3", {"m2": mod(a), "m3": mod(a)}),      # links m2 and m3
        _item("test_a.py", "t4", {"m3": mod(a)}),
        _item("test_a.py", "t5", {"f": ("function", a), "render_cache": ("session", "tests")}),
        _item("test_a.py", "t6", {"real": mod(a), REAL_GROUP: ("session", "tests")}),
        _item("test_b.py", "t7", {"m1": mod(b)}),                     # same name, another file
        _item("test_b.py", "t8", {REAL_GROUP: ("session", "tests")}),
        _item("test_b.py", "t9", {"c": ("module", "tests")}),         # a conftest's module fixture
    ]
    g = xdist_groups(items)
    key = {it.nodeid.split("::")[1]: g.get(it.nodeid) for it in items}
    assert key["t1"] is not None and key["t2"] is not None and key["t7"] is not None
    assert key["t2"] == key["t3"] == key["t4"] != key["t1"]
    assert key["t7"] not in (key["t1"], key["t2"])
    assert key["t5"] is None and key["t9"] is None
    assert key["t6"] == key["t8"] == REAL_GROUP
