from pathlib import Path

import pytest

from bayes_cf.cli import main
from bayes_cf.errors import SpecError
from bayes_cf.specs import INFERENCE_DIR, InferenceSpec, MEANS, MODELS_DIR, ModelSpec, RESIDUALS, load_inference_spec, load_model_spec, shipped_specs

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
    assert s.map.batch_size == 0 and s.map.min_steps >= 1000   # the spans per step are each model spec's
    per_step = {n: load_model_spec(MODELS_DIR / f"{n}.toml").segments.per_step for n in shipped_specs("model")}
    assert {n for n, k in per_step.items() if k != 1} == {f"{m}-{r}" for m in ("deepar", "mlp") for r in RESIDUALS}
    assert {per_step["deepar-gibbs"], per_step["mlp-gibbs"]} == {16}   # the IDM and hybrid: one span, the paper's
    assert load_inference_spec(INFERENCE_DIR / "map-closed-loop.toml").map.batch_size == 1
    assert s.split.test_selection == "random"
    assert InferenceSpec.from_dict(s.to_dict()) == s


def test_the_shipped_closed_loop_spec_selects_the_epoch_by_the_rollouts_crps_alone():
    s = load_inference_spec("map-closed-loop")
    assert s.map.objective == "closed_loop" and s.map.selection == "crps" and s.map.selection_nll_weight == 0.0
    assert InferenceSpec().map.selection_nll_weight == 1.0   # [map]'s own default adds the validation NLL


@pytest.mark.parametrize("text,key,words", [
    ('name="x"\nmean="idm"\nresidual="se"\nfoo=1\n', "foo", "unknown key"),
    ('mean="idm"\nresidual="se"\n', "name", "required field is missing"),
    ('name="x"\nmean="lstm"\nresidual="se"\n', "mean", "must be one of"),
    ('name="x"\nmean="idm"\nresidual="se"\n[segments]\nlength="long"\n', "segments.length", "must be int"),
    ('name="x"\nmean="idm"\nresidual="se"\n[mean_options]\nhidden=3\n', "mean_options.hidden", "unknown key for the idm"),
    ('name="x"\nmean="mlp"\nresidual="se"\n[segments]\nwarmup=2\n', "segments.warmup", "warm-up"),
    ('name="x"\nmean="idm"\nresidual="se"\n[noise]\nsigma_0=0.0\n', "noise.sigma_0", "positive"),
    ('name="x"\nmean="idm"\nresidual="se"\n[priors]\nv1=[1.0, 0.5]\n', "priors.v1", "unknown key"),
    ('name="x"\nmean="idm"\nresidual="se"\n[priors]\nT=[1.2]\n', "priors.T", "must be [median, log_sd]"),
    ('name="x"\nmean="idm"\nresidual="se"\n[priors]\nT=[1.2, -0.4]\n', "priors.T.log_sd", "positive"),
    ('name="x"\nmean="idm"\nresidual="se"\n[priors]\nT={family="gamma"}\n', "priors.T.family", "must be one of"),
    ('name="x"\nmean="idm"\nresidual="se"\n[priors]\nT={family="fixed"}\n', "priors.T.value", "needs value"),
    ('name="x"\nmean="idm"\nresidual="gibbs"\n[priors]\nlengthscale=1.0\n', "priors.lengthscale",
     "does not have"),
    ('name="x"\nmean="deepar"\nresidual="se"\n[priors]\nT=1.2\n', "priors.T", "does not have"),
    ('name="x"\nmean="idm"\nresidual="se"\n[mean_options]\ndelta=0.0\n', "mean_options.delta", "positive"),
    ('name="x"\nmean="idm"\nresidual="se"\n[hyperpriors]\ntau=0.3\n', "hyperpriors.tau", "unknown key"),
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


def test_priors_live_with_the_model_in_three_forms(tmp_path):
    (tmp_path / "m.toml").write_text('base = "idm-se"\n[priors]\nT = 1.4\nv0 = {family = "lognormal", median = 28.0, '
                                     'log_sd = 0.3}\nsigma_0 = {family = "fixed", value = 0.08}\n'
                                     '[hyperpriors]\ntau_scale = 0.5\n')
    m = load_model_spec(tmp_path / "m.toml")
    assert m.fixed() == {"T": 1.4, "sigma_0": 0.08}
    assert (m.priors["v0"].median, m.priors["v0"].log_sd) == (28.0, 0.3)
    assert m.priors["s0"] == load_model_spec("idm-se").priors["s0"]           # the base's, entry by entry
    assert (m.hyperpriors.tau_scale, m.hyperpriors.lkj_concentration) == (0.5, 2.0)
    assert ModelSpec.from_dict(m.to_dict()) == m
    # a variant may turn a fixed parameter back into a prior: an entry is replaced whole, not merged
    (tmp_path / "n.toml").write_text('base = "m.toml"\n[priors]\nsigma_0 = [0.1, 0.5]\n')
    assert "sigma_0" not in load_model_spec(tmp_path / "n.toml").fixed()
    # the priors left the inference spec: an old one that still has them is told where they went
    f = tmp_path / "inf.toml"
    f.write_text('method = "nuts"\n[priors]\nT = [1.2, 0.4]\n')
    with pytest.raises(SpecError, match="priors belong to the model") as e:
        load_inference_spec(f)
    assert e.value.key == "priors"


def test_a_parameter_fixed_by_name_is_held_by_map_and_the_idm_uses_delta(tmp_path):
    import torch

    from bayes_cf.dynamics import simulate_truth
    from bayes_cf.fitting import fit_map
    from bayes_cf.model import CarFollowingModel

    data = simulate_truth(n_pairs=4, duration=30, seed=0)
    spec = ModelSpec.from_dict(dict(name="x", mean="idm", residual="se", priors={"T": 1.7, "lengthscale": 0.8}))
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 2, "min_steps": 1, "batch_size": 4},
                                   "split": {"n_test": 0}})
    fit = fit_map(spec, inf, data, seed=0, quiet=True)
    fitted = {k: float(v.detach()) for k, v in fit.model.mean.params().items()}
    assert fitted["T"] == pytest.approx(1.7, abs=1e-12)
    assert float(fit.model.residual.lengthscale.detach()) == pytest.approx(0.8, abs=1e-12)
    assert fitted["v0"] != pytest.approx(30.0, abs=1e-6)   # the others move
    x = torch.tensor([[[20.0, 1.0, 20.0]]])

    def accel(**options):
        spec = ModelSpec.from_dict(dict(name="y", mean="idm", residual="se", mean_options=options))
        return float(CarFollowingModel(spec, 0.2).mean(x).a.detach())

    a4, a2 = accel(), accel(delta=2.0)
    # a = a_max (1 - (v/v0)^delta - (s*/s)^2) with v/v0 = 2/3: the free-road terms differ by (2/3)^2 - (2/3)^4
    assert a2 - a4 == pytest.approx(-1.0 * ((2 / 3) ** 2 - (2 / 3) ** 4), rel=1e-9)


def test_bad_inference_spec_and_invalid_toml(tmp_path):
    f = tmp_path / "inf.toml"
    f.write_text('method = "map"\n[map]\nlearning_rate = 0.1\n')
    with pytest.raises(SpecError, match="map.learning_rate"):
        load_inference_spec(f)
    f.write_text('method = "map"\n[map\n')
    with pytest.raises(SpecError, match="not valid TOML"):
        load_inference_spec(f)
    f.write_text('method = "map"\n[map]\nselection_nll_weight = -1.0\n')
    with pytest.raises(SpecError, match="map.selection_nll_weight"):
        load_inference_spec(f)


@pytest.mark.parametrize("name", ["../../../escaped", "a/b", "a\\\\b", "..", "a..b", ".hidden", "-dash", "x" * 101,
                                  "tab\\tname", "space name", "nul\\u0000"])
def test_a_name_that_would_escape_or_break_a_folder_is_refused(tmp_path, name):
    spec = tmp_path / "bad.toml"
    spec.write_text(f'name = "{name}"\nmean = "idm"\nresidual = "se"\n')
    with pytest.raises(SpecError, match="key 'name'.*cannot name a folder") as err:
        load_model_spec(spec)
    assert str(spec) in str(err.value) and len(str(err.value).splitlines()) == 1


def test_safe_names_pass_and_a_variants_file_stem_is_checked_as_its_name(tmp_path):
    for name in ("idm-se", "IDM_se.2", "a" * 100, "0x"):
        (tmp_path / "ok.toml").write_text(f'name = "{name}"\nmean = "idm"\nresidual = "se"\n')
        assert load_model_spec(tmp_path / "ok.toml").name == name
    variant = tmp_path / "my variant.toml"               # no name: the stem names it, and has a space
    variant.write_text('base = "idm-se"\n')
    with pytest.raises(SpecError, match="my variant.toml, key 'name'"):
        load_model_spec(variant)


def test_nuts_worker_processes_are_bounded(tmp_path):
    spec = tmp_path / "nuts.toml"
    spec.write_text('method = "nuts"\n[nuts]\nworkers = 100000\n')
    with pytest.raises(SpecError, match="nuts.workers.*between 1 and 1,024"):
        load_inference_spec(spec)


def test_every_shipped_spec_round_trips_through_its_dict():
    """What a run folder stores reloads: every shipped model and inference spec, defaults included (a sentinel
    such as ``shuffle_seed = -1`` among them)."""
    from bayes_cf.specs import load_inference_spec, load_model_spec, shipped_specs

    for kind, load, cls in (("model", load_model_spec, ModelSpec), ("inference", load_inference_spec,
                                                                    InferenceSpec)):
        for name in shipped_specs(kind):
            spec = load(name)
            assert cls.from_dict(spec.to_dict()) == spec, name
    assert InferenceSpec.from_dict({"method": "map", "map": {"shuffle_seed": 3}}).map.shuffle_seed == 3
    with pytest.raises(SpecError, match="shuffle_seed"):
        InferenceSpec.from_dict({"method": "map", "map": {"shuffle_seed": -2}})
