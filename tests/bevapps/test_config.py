from dataclasses import dataclass

import pytest

from bevapps.sources import RasterConfig
from bevcore.tomlconfig import dataclass_from_dict, load_toml
from layout import InputFormatError


@dataclass(frozen=True)
class Inner:
    a: int = 1
    b: float = 2.0
    names: tuple[str, ...] = ("x",)


def test_dataclass_from_dict_types():
    c = dataclass_from_dict(Inner, {"a": 3, "b": 4, "names": ["p", "q"]})
    assert c == Inner(3, 4.0, ("p", "q"))


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"c": 1}, "unknown key.*c; valid keys: a, b, names"),
        ({"a": "3"}, "a must be an integer"),
        ({"a": True}, "a must be an integer"),
        ({"b": "x"}, "b must be a number"),
        ({"names": "p"}, "names must be a list"),
    ],
    ids=["unknown", "str-for-int", "bool-for-int", "str-for-float", "str-for-list"],
)
def test_dataclass_from_dict_errors(data, match):
    with pytest.raises(InputFormatError, match=match):
        dataclass_from_dict(Inner, data)


def test_load_toml_errors(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("a = [1,\n")
    with pytest.raises(InputFormatError, match="c.toml: invalid TOML"):
        load_toml(p)
    with pytest.raises(InputFormatError, match="not found"):
        load_toml(tmp_path / "missing.toml")


def test_validation_error_is_reported_with_file(tmp_path):
    with pytest.raises(InputFormatError, match="valid modes"):
        dataclass_from_dict(RasterConfig, {"mode": "fancy"}, tmp_path / "r.toml")


def test_lazy_getattr_imports_on_first_use_and_names_the_package():
    import types

    from bevcore.lazy import lazy_getattr

    namespace: dict = {}
    getattr_ = lazy_getattr("pkg", {"sqrt": "math"}, namespace)
    import math

    assert getattr_("sqrt") is math.sqrt
    assert namespace == {"sqrt": math.sqrt}  # stored: the next access does not come back
    with pytest.raises(AttributeError, match="module 'pkg' has no attribute 'cos'"):
        getattr_("cos")
    module = types.ModuleType("pkg")
    module.__getattr__ = lazy_getattr("pkg", {"pi": "math"}, vars(module))
    assert module.pi == math.pi and "pi" in vars(module)
