from pathlib import Path

import pytest

from bayes_cf.cli import main
from bayes_cf.errors import SpecError
from bayes_cf.specs import MEANS, RESIDUALS, InferenceSpec, ModelSpec, load_inference_spec, load_model_spec

ROOT = Path(__file__).resolve().parents[1]


def test_twelve_model_specs_parse_and_are_named_after_their_file():
    files = sorted((ROOT / "models").glob("*.toml"))
    assert len(files) == 12
    seen = set()
    for f in files:
        s = load_model_spec(f)
        assert f.stem == s.name == f"{s.mean}-{s.residual}"
        assert ModelSpec.from_dict(s.to_dict()) == s
        seen.add((s.mean, s.residual))
    assert seen == {(m, r) for m in MEANS for r in RESIDUALS}


def test_map_spec_has_the_papers_settings():
    s = load_inference_spec(ROOT / "inference" / "map.toml")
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
