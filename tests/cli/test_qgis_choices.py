import ast, pathlib
def test_qgis_resampling_choices_are_the_engines():
    from ufm_coreg.config import RESAMPLINGS
    src = pathlib.Path(__file__).resolve().parents[2] / "qgis_plugin" / "ufm_coreg_qgis" / "algorithm.py"
    tree = ast.parse(src.read_text())
    names = None
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "RESAMPLINGS" for t in node.targets):
            names = [e.value for e in node.value.generators[0].iter.elts]
    assert names is not None
    assert names[:4] == ["nearest", "bilinear", "cubic", "lanczos"]  # saved models keep their indices
    assert set(names) == set(RESAMPLINGS) - {"near"}


def test_qgis_matcher_choices_are_the_registrys():
    """The dialog's matcher enum is the registry's choices, names and labels, in the registry's order
    (saved models keep their indices: a new matcher goes at the end)."""
    from ufm_coreg.config import MATCHERS
    from ufm_coreg.matching.registry import MATCHER_CHOICES
    src = pathlib.Path(__file__).resolve().parents[2] / "qgis_plugin" / "ufm_coreg_qgis" / "algorithm.py"
    tree = ast.parse(src.read_text())
    items = None
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "MATCHERS" for t in node.targets):
            items = ast.literal_eval(node.value)
    assert items is not None
    assert [tuple(i) for i in items] == list(MATCHER_CHOICES)
    assert tuple(name for name, _ in MATCHER_CHOICES) == MATCHERS
    assert MATCHERS[:7] == ("auto", "ufm", "classical", "sift", "orb", "akaze", "structural")
