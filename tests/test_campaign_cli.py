"""``safemm campaign``: bad input exits 2 with one line naming the offending key or folder."""

from safemm.cli import main as safemm_main


def test_spec_error_exits_2_naming_the_key(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text('scenario = "car_paper"\n[campaign]\nname = "x"\nepisodes = 3\n'
                    '[campaign.obstacles]\nshfit = 0.2\n')
    assert safemm_main(["campaign", "run", str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "unknown key 'campaign.obstacles.shfit'" in err[0] and "did you mean 'shift'?" in err[0]
    assert not (tmp_path / "o").exists()


def test_bad_folders_and_flags_exit_2(tmp_path, capsys):
    from safemm.campaign.cli import main

    assert main(["report", str(tmp_path)]) == 2
    assert "holds no campaign results" in capsys.readouterr().err
    assert main(["record", str(tmp_path), "--episode", "1"]) == 2
    assert "not a campaign results folder" in capsys.readouterr().err
    spec = tmp_path / "ok.toml"
    spec.write_text('scenario = "car_paper"\n[campaign]\nname = "x"\nepisodes = 3\n')
    assert main(["run", str(spec), "--limit", "0"]) == 2
    assert "--limit must be positive, got 0" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "nope.toml")]) == 2
    assert "no campaign file" in capsys.readouterr().err


def test_a_folder_of_another_campaign_is_refused(tmp_path, capsys):
    from safemm.campaign.cli import main
    from safemm.campaign.results import ResultStore
    from safemm.campaign.spec import spec_from_dict

    other = spec_from_dict({"scenario": "car_paper", "campaign": {"name": "x", "episodes": 3, "seed": 9}})
    ResultStore(tmp_path / "o").bind(other)
    spec = tmp_path / "ok.toml"
    spec.write_text('scenario = "car_paper"\n[campaign]\nname = "x"\nepisodes = 3\n')
    assert main(["run", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert f"holds campaign 'x' with key {other.key}" in capsys.readouterr().err


def test_without_the_campaign_extra_one_line_says_what_to_install(tmp_path, capsys, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("ray", "pyarrow") else find_spec(name, *a))
    assert safemm_main(["campaign", "report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["safemm campaign: error: campaigns need ray, pyarrow (the campaign extra): "
                   "pip install -e '.[campaign]' (or pip install 'safemm[campaign]')"]
