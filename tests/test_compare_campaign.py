"""Campaign files and the run matrix of roboloc compare: strict parsing, one-line errors
naming the key / listing the valid values, not-applicable configurations with reasons."""

from __future__ import annotations

from pathlib import Path

import pytest

from roboloc.compare import Campaign, load_campaign, plan
from roboloc.errors import ConfigError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
LAB = EXAMPLES / "paper_lab.toml"
TWO = EXAMPLES / "paper_lab_two_heights.toml"


def _write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(f'scenarios = ["{LAB}"]\n' + body, encoding="utf-8")
    return p


def test_the_default_campaign_loads() -> None:
    c = load_campaign(EXAMPLES / "paper_campaign.toml")
    assert [s.name for s in c.scenarios] == ["paper_lab", "paper_lab_two_heights"]
    assert c.filters == ("kf", "ekf", "ukf", "pf", "grid")
    assert c.dims == (2, 3) and c.speeds == (0.5, 1.0) and len(c.seeds) == 30
    assert len(c.configurations()) == 2 * 5 * 5 * 2 * 2
    assert c.overrides["dims"]["3"] == {"prior.heading": 0.0, "prior.heading_sigma": 0.3}


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("colour = 1\n", r"key 'colour': unknown key; allowed keys are"),
        ("[axes]\nfilter = ['ekf']\n", r"key 'axes.filter': unknown key"),
        ("[axes]\nfilters = ['ekf', 'lkf']\n", r"unknown value 'lkf'; valid values: kf, ekf, ukf"),
        ("[axes]\nsensors = ['imu+lidar']\n", r"unknown sensor 'lidar' in 'imu\+lidar'; valid"),
        ("[axes]\ndims = [2, 4]\n", r"axes.dims': unknown value 4; valid values: 2, 3"),
        ("[axes]\nfilters = []\n", r"axes.filters': empty \(the matrix would be empty\)"),
        ("seeds = 0\n", r"key 'seeds': expected at least 1 replicate"),
        ("seeds = []\n", r"key 'seeds': empty list"),
        ("[axes]\nspeeds = [-1.0]\n", r"axes.speeds': expected speeds > 0"),
        ("[run]\nfilter = 'pf'\n", r"key 'run.filter': set by the campaign's axes"),
        ("[run]\nparticles = { n_particle = 10 }\n", r"key 'run': .*particles.n_particle"),
        (
            "[overrides.filter.pf]\nparticles = { n_particles = 10 }\n",
            r"overrides.filter.pf': 'pf' is not a value",
        ),
        ("[overrides.colour.red]\nx = 1\n", r"key 'overrides.colour': unknown key"),
        ("[statistics]\nmetrics = ['rmse']\n", r"statistics.metrics': unknown value 'rmse'"),
        ("[statistics]\nn_boot = 5\n", r"statistics.n_boot': expected an integer >= 100"),
        (
            "[statistics]\nci_method = 'bc'\n",
            r"statistics.ci_method': unknown value 'bc'; valid values: percentile, bca",
        ),
        ("[scenario]\ndims = 3\n", r"key 'scenario.dims': set by the campaign"),
    ],
)
def test_bad_campaign_files_give_one_line_errors(tmp_path: Path, body: str, match: str) -> None:
    p = _write(tmp_path, body)
    with pytest.raises(ConfigError, match=match) as info:
        load_campaign(p)
    assert "\n" not in str(info.value)
    assert str(p) in str(info.value)


def test_missing_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="campaign file not found"):
        load_campaign(tmp_path / "none.toml")
    p = tmp_path / "c.toml"
    p.write_text('scenarios = ["nope.toml"]\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"nope\.toml: scenario file not found"):
        load_campaign(p)
    p.write_text("name = 'x'\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="key 'scenarios': missing"):
        load_campaign(p)


def test_from_axes_validates_like_the_file() -> None:
    with pytest.raises(ConfigError, match="valid values: kf, ekf, ukf, grid, pf"):
        Campaign.from_axes(LAB, filters="ekf,kalman")
    with pytest.raises(ConfigError, match="valid sensors"):
        Campaign.from_axes(LAB, sensors="uwb")
    with pytest.raises(ConfigError, match="expected at least 1 replicate"):
        Campaign.from_axes(LAB, seeds=0)
    c = Campaign.from_axes(LAB, filters="ekf, ukf", sensors="imu+uwb_range,uwb_range", seeds=3)
    assert c.filters == ("ekf", "ukf") and c.sensors == ("imu+uwb_range", "uwb_range")
    # no dims / speeds: the scenario's own
    assert {(k.dims, k.speed) for k in c.configurations()} == {(2, 1.0)}


def test_run_ids_and_seeds_are_stable_and_log_seeds_shared_across_filters() -> None:
    c = Campaign.from_axes(LAB, filters="ekf,ukf", sensors="uwb_range", seeds=2, duration=3.0)
    s1 = c.run_specs(c.configurations())
    s2 = Campaign.from_axes(
        LAB, filters="ekf,ukf", sensors="uwb_range", seeds=2, duration=3.0
    ).run_specs(c.configurations())
    assert [s.run_id for s in s1] == [s.run_id for s in s2]
    by = {(s.config.filter, s.replicate): s for s in s1}
    # the same replicate simulates the same log for every filter (paired comparisons) ...
    assert by["ekf", 0].sim_seed == by["ukf", 0].sim_seed != by["ekf", 1].sim_seed
    # ... but the filter's own randomness differs
    assert by["ekf", 0].run_seed != by["ukf", 0].run_seed
    assert len({s.run_id for s in s1}) == 4
    # a different duration is a different run
    c3 = Campaign.from_axes(LAB, filters="ekf,ukf", sensors="uwb_range", seeds=2, duration=4.0)
    assert not {s.run_id for s in s1} & {s.run_id for s in c3.run_specs(c3.configurations())}


def test_not_applicable_configurations_are_listed_with_reasons() -> None:
    c = Campaign.from_axes(
        [LAB, TWO],
        filters="kf,ekf",
        sensors="imu,uwb_range,baro",
        dims="2,3",
        seeds=1,
        duration=3.0,
    )
    specs, na = plan(c)
    reasons = {k.label: why for k, why in na}
    ran = {s.config.label for s in specs}
    assert ran | set(reasons) == {k.label for k in c.configurations()}  # none dropped
    assert not ran & set(reasons)
    # a linear KF on raw ranges
    assert "'kf' needs linear models" in reasons["paper_lab/kf/uwb_range/2d/1.0"]
    # the IMU alone: nothing corrects the dead reckoning
    assert "control inputs only" in reasons["paper_lab/ekf/imu/2d/1.0"]
    # the paper's lab: anchors in one plane cannot fix 3-D
    assert "one plane" in reasons["paper_lab/ekf/uwb_range/3d/1.0"]
    # a barometer: not simulated by these scenarios (and meaningless in 2-D)
    assert "simulates no baro" in reasons["paper_lab/ekf/baro/3d/1.0"]
    assert ran == {"paper_lab/ekf/uwb_range/2d/1.0", "paper_lab_two_heights/ekf/uwb_range/2d/1.0",
                   "paper_lab_two_heights/ekf/uwb_range/3d/1.0"}  # fmt: skip


def test_baro_in_2d_is_not_applicable(tmp_path: Path) -> None:
    two_floor = EXAMPLES / "two_floor.toml"
    c = Campaign.from_axes(two_floor, filters="ekf", sensors="uwb_range+baro", dims="2", seeds=1)
    with pytest.raises(ConfigError, match="no configuration is applicable") as info:
        plan(c)
    assert "barometer measures height" in str(info.value)


def test_narrowing_axes_drops_overrides_of_removed_values() -> None:
    c = load_campaign(EXAMPLES / "paper_campaign.toml")
    n = c.with_axes(dims="2", filters="ekf", seeds=2)
    assert n.dims == (2,) and n.filters == ("ekf",) and n.seeds == (0, 1)
    assert n.overrides.get("dims", {}) == {}
    assert c.with_axes(dims="3").overrides["dims"]["3"] == {
        "prior.heading": 0.0,
        "prior.heading_sigma": 0.3,
    }


def test_ci_method_is_read_and_kept_in_the_document(tmp_path: Path) -> None:
    assert load_campaign(_write(tmp_path, "")).ci_method == "percentile"
    c = load_campaign(_write(tmp_path, "[statistics]\nci_method = 'bca'\n"))
    assert c.ci_method == "bca" and c.to_document()["statistics"]["ci_method"] == "bca"
    assert Campaign.from_axes(LAB, ci_method="bca").ci_method == "bca"
