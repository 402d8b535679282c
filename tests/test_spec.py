"""Model specs: every built-in loads; bad specs get one-line errors naming file and key."""

from __future__ import annotations

import pytest

from mmcsa_sym.errors import SpecError
from mmcsa_sym.spec import builtin_model_names, load_model

EXPECTED = {
    "two-lines": ("curve", ["line", "line"]),
    "two-parabolas": ("curve", ["parabola", "parabola"]),
    "line-parabola": ("curve", ["line", "parabola"]),
    "four-parabolas": ("curve", ["parabola"] * 4),
    "two-planes": ("surface", ["plane", "plane"]),
    "two-paraboloids": ("surface", ["paraboloid", "paraboloid"]),
    "plane-paraboloid": ("surface", ["plane", "paraboloid"]),
    "mpa-curve": ("curve", ["parabola"]),
    "mpa-surface": ("surface", ["paraboloid"]),
    "two-cubics": ("curve", ["custom", "custom"]),
}


def test_builtin_models():
    assert set(builtin_model_names()) == set(EXPECTED)
    for name, (kind, fams) in EXPECTED.items():
        spec = load_model(name)
        assert spec.name == name and spec.kind == kind
        assert [c.family for c in spec.components] == fams
        assert [c.anchored for c in spec.components] == [True] + [False] * (len(fams) - 1)
        assert load_model(spec) is spec


def test_path_and_name_give_the_same_model(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(
        'kind = "surface"\n[[component]]\nfamily = "plane"\n[[component]]\nfamily = "plane"\n'
    )
    spec = load_model(path)
    assert spec.name == "mine" and spec.digest == load_model("two-planes").digest
    assert load_model(str(path)).digest == spec.digest


def _write(tmp_path, text, name="bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('kind = "surface"\n[[component]]\nfamily = "cone"\n', ["component[0].family", "cone"]),
        ('kind = "curve"\n[[component]]\nfamily = "plane"\n', ["component[0].family", "surface"]),
        (
            'kind = "curve"\n[[component]]\nexpr = "a*t + b"\nparams = ["a"]\n',
            ["component[0].expr", "'b'"],
        ),
        (
            'kind = "curve"\n[[component]]\nexpr = "a*t"\nparams = ["a", "b"]\n',
            ["component[0].params", "'b'", "not used"],
        ),
        ('kind = "curve"\n[[component]]\nexpr = "a*t"\n', ["component[0].params", "missing"]),
        (
            'kind = "curve"\n[[component]]\nfamily = "line"\nparams = ["b"]\n',
            ["component[0].params", "built-in"],
        ),
        (
            'kind = "curve"\n[[component]]\nexpr = "a*x"\nparams = ["a"]\n',
            ["component[0].expr", "'x'"],
        ),
        (
            'kind = "curve"\n[[component]]\nexpr = "a.real*t"\nparams = ["a"]\n',
            ["component[0].expr"],
        ),
        ('kind = "curve"\n', ["component", "at least one"]),
        ('kind = "curve"\ncomponent = []\n', ["zero components"]),
        ('kind = "blob"\n[[component]]\nfamily = "line"\n', ["'kind'"]),
        ('[[component]]\nfamily = "line"\n', ["missing key 'kind'"]),
        ('kind = "curve"\ncolour = 1\n[[component]]\nfamily = "line"\n', ["unknown key 'colour'"]),
        (
            'kind = "curve"\n[[component]]\nfamily = "line"\nanchor = true\n',
            ["component[0]", "unknown key 'anchor'"],
        ),
        (
            'kind = "curve"\n[[component]]\nfamily = "line"\n[[component]]\nfamily = "line"\n'
            "anchored = true\n",
            ["exactly one component must be anchored"],
        ),
        (
            'kind = "curve"\n[[component]]\nfamily = "line"\nanchored = "yes"\n',
            ["component[0].anchored"],
        ),
        ('kind = "curve"\n[[component]]\nexpr = "a*t"\nparams = ["a", "a"]\n', ["twice"]),
        ('kind = "curve"\n[[component]]\nexpr = "t*t"\nparams = ["t"]\n', ["coordinate"]),
    ],
)
def test_bad_specs_name_the_file_and_key(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(SpecError) as info:
        load_model(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path))
    for word in words:
        assert word in message


def test_not_toml_reports_the_line(tmp_path):
    path = _write(tmp_path, 'kind = "curve"\n[[component]\nfamily = "line"\n')
    with pytest.raises(SpecError, match=r"not valid TOML.*line 2"):
        load_model(path)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00kind")
    with pytest.raises(SpecError, match="UTF-8"):
        load_model(binary)


def test_code_in_expr_never_runs(tmp_path, monkeypatch):
    sentinel = tmp_path / "pwned"
    payloads = [
        f"__import__('os').system('touch {sentinel}')",
        f"open('{sentinel}', 'w').write('x')",
        "().__class__.__bases__[0].__subclasses__()",
        f"exec(\"open('{sentinel}','w')\")",
        "lambda: 0",
    ]
    import builtins

    def forbidden(*args, **kwargs):
        raise AssertionError("user text reached eval/exec")

    monkeypatch.setattr(builtins, "eval", forbidden)
    monkeypatch.setattr(builtins, "exec", forbidden)
    for payload in payloads:
        # A TOML literal string ('''...''') carries the payload verbatim.
        text = f"kind = 'curve'\n[[component]]\nexpr = '''{payload}'''\nparams = ['a']\n"
        path = _write(tmp_path, text)
        with pytest.raises(SpecError, match=r"component\[0\]\.expr"):
            load_model(path)
    assert not sentinel.exists()


def test_unknown_name_and_missing_files():
    with pytest.raises(SpecError, match="not a built-in model"):
        load_model("no-such-model")
    with pytest.raises(SpecError, match="no such file"):
        load_model("missing/dir/model.toml")


_AT_ANCHOR = [
    # (kind, expr, params, message after "component[1].expr: ")
    ("curve", "a/t + b*t + c", ["a", "b", "c"], "singular at t = 0 (the anchor point)"),
    ("curve", "a*log(t)", ["a"], "singular at t = 0 (the anchor point)"),
    (
        "curve",
        "a*sqrt(t) + b",
        ["a", "b"],
        "not differentiable at t = 0 (the anchor point): d/dt is not finite",
    ),
    (
        "curve",
        "a*t*sqrt(t)",
        ["a"],
        "not twice differentiable at t = 0 (the anchor point): d2/dtdt is not finite",
    ),
    ("surface", "a*u + b/v", ["a", "b"], "singular at u = v = 0 (the anchor point)"),
    ("surface", "sqrt(a)*u + v", ["a"], None),  # singular in a parameter only at a = 0: allowed
    ("surface", "a*u*v + sqrt(b + u)", ["a", "b"], None),
    ("curve", "c*sqrt(t**2 + 1)", ["c"], None),  # smooth at 0, not a polynomial
]


@pytest.mark.parametrize(("kind", "expr", "params", "message"), _AT_ANCHOR)
def test_families_are_checked_at_the_anchor_point_when_loaded(
    tmp_path, kind, expr, params, message
):
    first = "line" if kind == "curve" else "plane"
    text = (
        f"kind = '{kind}'\n[[component]]\nfamily = '{first}'\n"
        f"[[component]]\nexpr = '{expr}'\nparams = {params!r}\n"
    )
    path = _write(tmp_path, text)
    if message is None:
        assert load_model(path).components[1].expr == expr
        return
    with pytest.raises(SpecError) as info:
        load_model(path)
    assert str(info.value) == f"{path}: component[1].expr: {message}"
