"""The shipped specs' catalogue: ``bayes-cf spec list`` names every one, and ``bayes-cf spec show`` prints TOML
that parses back to the same spec, for every shipped spec and for a user's spec built on a base."""

from __future__ import annotations

from pathlib import Path

import pytest

import cli_runner

from bayes_cf.specs import load_inference_spec, load_model_spec, shipped_specs
from bayes_cf.specs.catalog import composed_toml, dump_toml, spec_catalogue

ROOT = Path(__file__).resolve().parents[1]
LOADERS = {"model": load_model_spec, "inference": load_inference_spec}


def cli(*args):
    return cli_runner.run(*args, cwd=ROOT, timeout=120)


@pytest.mark.parametrize("kind", ["model", "inference"])
def test_every_shipped_spec_composed_parses_back_to_itself(kind, tmp_path):
    for name in shipped_specs(kind):
        text = composed_toml(name, kind)
        path = tmp_path / f"{name}.toml"
        path.write_text(text)
        assert LOADERS[kind](path).to_dict() == LOADERS[kind](name).to_dict(), name


def test_a_spec_on_a_base_is_shown_with_the_base_applied(tmp_path):
    mine = tmp_path / "my-idm.toml"
    mine.write_text('base = "idm-se"\nname = "my-idm"\n[noise]\nsigma_v = 0.02\n')
    text = composed_toml(mine)          # its kind is found from its keys
    assert "\nbase =" not in text and 'name = "my-idm"' in text and "sigma_v = 0.02" in text
    assert 'residual = "se"' in text    # from the base
    again = tmp_path / "again.toml"
    again.write_text(text)
    assert load_model_spec(again).to_dict() == load_model_spec(mine).to_dict()


def test_dump_toml_writes_what_tomllib_reads():
    import tomllib

    table = {"name": 'a "quoted" name', "flag": True, "n": 3, "x": 0.1, "big": float("inf"), "skip": None,
             "xs": [1.0, 2.5], "sec": {"k": "v", "prior": {"family": "fixed", "value": 2.0}}}
    back = tomllib.loads(dump_toml(table))
    assert back == {k: v for k, v in table.items() if v is not None}


def test_spec_list_and_show_on_the_command_line():
    listed = cli("spec", "list")
    assert listed.returncode == 0, listed.stderr
    for row in spec_catalogue():
        assert row["name"] in listed.stdout
    assert "model specs:" in listed.stdout and "inference specs:" in listed.stdout
    shown = cli("spec", "show", "nuts")
    assert shown.returncode == 0 and 'method = "nuts"' in shown.stdout and "[nuts]" in shown.stdout
    unknown = cli("spec", "show", "no-such-spec")
    err = unknown.stderr.strip()
    assert unknown.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "no-such-spec" in err and "idm-se" in err
    wrong_kind = cli("spec", "show", "idm-se", "--kind", "inference")
    assert wrong_kind.returncode == 2 and len(wrong_kind.stderr.strip().splitlines()) == 1
