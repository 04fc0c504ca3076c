from pathlib import Path

import pytest

from bayes_cf.cli import main
from bayes_cf.errors import SpecError
from bayes_cf.specs import INFERENCE_DIR, InferenceSpec, MEANS, MODELS_DIR, ModelSpec, RESIDUALS, load_inference_spec, load_model_spec

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_model_specs_parse_are_named_after_their_file_and_cover_the_paper():
    seen = set()
    for f in sorted(MODELS_DIR.glob("*.toml")):
        s = load_model_spec(f)
        assert f.stem == s.name
        assert ModelSpec.from_dict(s.to_dict()) == s
        assert load_model_spec(f.stem) == s          # a shipped spec by its name
        seen.add((s.mean, s.residual))
    assert {(m, r) for m in MEANS for r in RESIDUALS} <= seen   # the paper's twelve, and room for more


def test_a_variant_is_a_few_lines_on_a_base(tmp_path):
    (tmp_path / "idm-se-long.toml").write_text('base = "idm-se"\n[residual_init]\nlengthscale = 2.5\n')
    v = load_model_spec(tmp_path / "idm-se-long.toml")
    base = load_model_spec("idm-se")
    assert v.name == "idm-se-long" and v.residual_init.lengthscale == 2.5
    assert v.residual_init.sigma == base.residual_init.sigma and v.mean_options == base.mean_options
    # a base by relative path, two levels deep; a changed mean starts its options afresh
    (tmp_path / "deep.toml").write_text('base = "idm-se-long.toml"\nname = "deep"\nresidual = "matern52"\n')
    d = load_model_spec(tmp_path / "deep.toml")
    assert (d.name, d.residual, d.residual_init.lengthscale) == ("deep", "matern52", 2.5)
    (tmp_path / "mlp.toml").write_text('base = "idm-se"\nmean = "mlp"\n')
    m = load_model_spec(tmp_path / "mlp.toml")
    assert m.mean == "mlp" and "v0" not in m.mean_options
    # an inference spec composes the same way
    (tmp_path / "short.toml").write_text('base = "map"\n[map]\nmax_epochs = 7\n')
    i = load_inference_spec(tmp_path / "short.toml")
    assert i.map.max_epochs == 7 and i.map.lr == load_inference_spec("map").map.lr


@pytest.mark.parametrize("text,words", [
    ('base = "no-such-spec"\n', "no shipped model spec of that name"),
    ('base = 3\n', "must be a spec name or path"),
    ('base = "loop.toml"\n', "cycle"),
])
def test_bad_bases_are_named(tmp_path, text, words):
    (tmp_path / "loop.toml").write_text(text)
    with pytest.raises(SpecError, match=words) as e:
        load_model_spec(tmp_path / "loop.toml")
    assert "loop.toml" in str(e.value) or "no-such-spec" in str(e.value)


def test_an_unknown_spec_name_lists_the_shipped_ones():
    with pytest.raises(SpecError, match="shipped: .*idm-se"):
        load_model_spec("idm-sx")


def test_map_spec_has_the_papers_settings():
    s = load_inference_spec(INFERENCE_DIR / "map.toml")
    assert (s.map.lr, s.map.weight_decay, s.map.clip_norm, s.map.max_epochs) == (1e-3, 1e-3, 1.0, 500)
    assert s.map.batch_size == 1 and s.map.min_steps >= 1000   # one span per optimiser step, as the paper
    assert s.split.test_selection == "random"
    assert InferenceSpec.from_dict(s.to_dict()) == s


@pytest.mark.parametrize("text,key,words", [
    ('name="x"\nmean="idm"\nresidual="se"\nfoo=1\n', "foo", "unknown key"),
    ('mean="idm"\nresidual="se"\n', "name", "required field is missing"),
    ('name="x"\nmean="lstm"\nresidual="se"\n', "mean", "must be one of"),
    ('name="x"\nmean="idm"\nresidual="se"\n[segments]\nlength="long"\n', "segments.length", "must be int"),
    ('name="x"\nmean="idm"\nresidual="se"\n[mean_options]\nhidden=3\n', "mean_options.hidden", "unknown key for the idm"),
    ('name="x"\nmean="mlp"\nresidual="se"\n[segments]\nwarmup=2\n', "segments.warmup", "warm-up"),
    ('name="x"\nmean="idm"\nresidual="se"\n[noise]\nsigma_0=0.0\n', "noise.sigma_0", "positive"),
])
def test_bad_model_specs_name_file_and_key(tmp_path, text, key, words, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(SpecError) as info:
        load_model_spec(f)
    assert info.value.key == key and words in str(info.value) and "bad.toml" in str(info.value)
    assert main(["fit", str(f), "--data", "fhwa-hv", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"key '{key}'" in err and not (tmp_path / "run").exists()


def test_bad_inference_spec_and_invalid_toml(tmp_path):
    f = tmp_path / "inf.toml"
    f.write_text('method = "map"\n[map]\nlearning_rate = 0.1\n')
    with pytest.raises(SpecError, match="map.learning_rate"):
        load_inference_spec(f)
    f.write_text('method = "map"\n[map\n')
    with pytest.raises(SpecError, match="not valid TOML"):
        load_inference_spec(f)


@pytest.mark.slow
def test_an_installed_wheel_runs_the_quick_demo_from_any_folder(tmp_path):
    """The specs are package data: a wheel, unpacked away from the checkout, finds them by name."""
    import subprocess
    import sys
    import zipfile

    import shutil

    src, wheels = tmp_path / "src", tmp_path / "wheels"  # built from a copy: no build folder in the checkout
    shutil.copytree(ROOT / "bayes_cf", src / "bayes_cf", ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / f, src / f)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(src)], check=True, capture_output=True, timeout=300)
    site = tmp_path / "site"
    with zipfile.ZipFile(next(wheels.glob("bayes_cf-*.whl"))) as z:
        z.extractall(site)
    assert (site / "bayes_cf" / "specs" / "models" / "idm-se.toml").is_file()
    away = tmp_path / "elsewhere"
    away.mkdir()
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(site), BAYES_CF_CACHE=str(tmp_path / "cache"))
    where = subprocess.run([sys.executable, "-c", "import bayes_cf; print(bayes_cf.__file__)"], cwd=away, env=env,
                           capture_output=True, text=True, check=True)
    assert where.stdout.strip().startswith(str(site))        # the unpacked wheel, not the checkout
    proc = subprocess.run([sys.executable, "-m", "bayes_cf", "demo", "--quick", "--quiet", "--out", "demo"], cwd=away,
                          env=env, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (away / "demo" / "report.html").is_file()
