"""Tests of the board's statistics from synthetic episodes (no episode is run): intervals
over runs against scipy's bootstrap, the score against the rank, the overall section,
families, agent folders of any name, and the schema of ``--check``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps
from scipy.stats import trim_mean

from controllers import families
from experiments import leaderboard
from experiments.leaderboard import REFERENCE, board_job
from experiments.stats import iqm, stratified_bootstrap

REPO = Path(__file__).resolve().parents[1]
SCALE = np.array([5e-3, 5e-3, 1e-2])  # the env's documented default error_scale
#: Per-axis shares of an episode's scaled RMSE: their mean is 1, so the episode's scaled RMSE
#: is the value it is built from.
AXES = np.array([0.5, 1.0, 1.5])


def episode(variant: str, seed: int, scaled: float, ret: float = 500.0) -> dict:
    """An episode record (``EPISODE_FIELDS``) whose scaled tracking-phase RMSE is ``scaled``."""
    rmse = (scaled * AXES * SCALE).tolist()
    # The tracking phase (the headline) is the value itself; the whole episode, with its
    # transient, is worse.
    return {"job": f"x/paper/{variant or 'run'}-{seed}", "variant": variant, "seed": seed,
            "rmse_tracking": rmse, "rmse_true": (1.5 * np.array(rmse)).tolist(),
            "rmse_transient": (4 * np.array(rmse)).tolist(), "settling_step": 10,
            "rmse_measured": rmse, "return": ret, "max_abs_u": 0.5,
            "tv_u": 1.0, "saturation": 0.0, "length": 700, "failed": False, "containment": [],
            "median_compute": 1e-5}


def agent_episodes(values: np.ndarray, returns: np.ndarray | None = None) -> list[dict]:
    """Episodes of an agent: ``values[s, k]`` the scaled RMSE of training seed s on
    evaluation seed k (the board's variant names)."""
    returns = np.full(values.shape, 500.0) if returns is None else returns
    return [episode(f"PKMTrackRandomError-v0_{s + 1}", 20_000 + k, values[s, k], returns[s, k])
            for s in range(values.shape[0]) for k in range(values.shape[1])]


def seed_values(means, episodes: int = 20, noise: float = 0.002, seed: int = 0) -> np.ndarray:
    """(seeds, episodes) scaled RMSEs around each training seed's mean."""
    rng = np.random.default_rng(seed)
    means = np.asarray(means, dtype=float)
    return means[:, None] + noise * rng.standard_normal((len(means), episodes))


# ----------------------------------------------------------------------------- intervals
@pytest.mark.slow
def test_the_interval_of_an_agent_is_scipys_bootstrap_over_its_seeds():
    """Percentile bootstrap over the per-seed means, checked against an independent
    ``scipy.stats.bootstrap`` (other RNG: within 15 % of the width)."""
    means = np.random.default_rng(1).uniform(0.05, 0.15, 8)  # 8 training seeds
    values = seed_values(means)
    returns = 690.0 - 100 * values + np.random.default_rng(2).normal(0, 1, values.shape)
    s = leaderboard.summarize(agent_episodes(values, returns), learned=True)
    per_seed = values.mean(axis=1)
    assert s["n"] == 8 and s["unit"] == "training run" and s["episodes"] == 160
    np.testing.assert_allclose(s["rmse_tracking_scaled_per_run"], per_seed, rtol=1e-12)
    assert s["rmse_tracking_scaled"] == pytest.approx(per_seed.mean(), rel=1e-12)
    for (lo, hi), data, statistic in (
            (s["rmse_tracking_scaled_ci"], per_seed, np.mean),
            (s["return_iqm_ci"], returns.mean(axis=1), lambda x: trim_mean(x, 0.25))):
        ref = sps.bootstrap((data,), statistic, n_resamples=20_000, method="percentile",
                            vectorized=False, random_state=np.random.default_rng(3))
        width = ref.confidence_interval.high - ref.confidence_interval.low
        assert lo == pytest.approx(ref.confidence_interval.low, abs=0.15 * width)
        assert hi == pytest.approx(ref.confidence_interval.high, abs=0.15 * width)
    assert s["return_iqm"] == pytest.approx(trim_mean(returns.mean(axis=1), 0.25), rel=1e-12)


def test_the_interval_is_not_narrower_than_the_spread_between_seeds():
    """Three seeds that differ a lot: the interval spans their means (with three runs the
    percentile bootstrap's 2.5 and 97.5 % points are the smallest and largest mean).  The
    old unit — seeds resampled independently for each evaluation episode — gave an interval
    several times narrower than that spread; this test fails on it."""
    values = seed_values([0.05, 0.09, 0.16])
    s = leaderboard.summarize(agent_episodes(values), learned=True)
    per_seed = values.mean(axis=1)
    spread = per_seed.max() - per_seed.min()
    lo, hi = s["rmse_tracking_scaled_ci"]
    assert hi - lo >= 0.99 * spread
    assert lo == pytest.approx(per_seed.min(), rel=1e-12)
    assert hi == pytest.approx(per_seed.max(), rel=1e-12)
    old_lo, old_hi = stratified_bootstrap(values, np.mean)  # (seeds, episodes), per episode
    assert old_hi - old_lo < 0.5 * spread  # what the board showed before


def test_a_controllers_runs_are_its_noise_seeds():
    values = np.random.default_rng(4).uniform(0.01, 0.03, 20)
    s = leaderboard.summarize([episode("", 20_000 + k, v) for k, v in enumerate(values)])
    assert s["n"] == 20 and s["unit"] == "episode" and s["variants"] == [""]
    ref = sps.bootstrap((values,), np.mean, n_resamples=20_000, method="percentile",
                        random_state=np.random.default_rng(5)).confidence_interval
    width = ref.high - ref.low
    assert s["rmse_tracking_scaled_ci"][0] == pytest.approx(ref.low, abs=0.15 * width)
    assert s["rmse_tracking_scaled_ci"][1] == pytest.approx(ref.high, abs=0.15 * width)


def test_an_agent_with_one_run_has_an_interval_of_one_run():
    """One training seed: n = 1, and nothing to resample (not the episodes' noise)."""
    values = seed_values([0.1], episodes=5)
    s = leaderboard.summarize(agent_episodes(values), learned=True)
    assert s["n"] == 1 and s["rmse_tracking_scaled_ci"] == [s["rmse_tracking_scaled"]] * 2


def test_runs_evaluated_on_different_seeds_are_refused():
    eps = agent_episodes(seed_values([0.1, 0.2], episodes=3))
    eps[-1] = {**eps[-1], "seed": 99}
    with pytest.raises(ValueError, match="episodes"):
        leaderboard.summarize(eps, learned=True)
    with pytest.raises(ValueError, match="episodes"):
        leaderboard.summarize([])


# ----------------------------------------------------------------------------- the score
def board_of(values: dict[str, np.ndarray], tracks=("paper",)) -> dict:
    """A board (``assemble``) of synthetic entries: ``values[entry]`` is (episodes,) for a
    built-in entry, (seeds, episodes) for an agent, the same on every track."""
    jobs, records = [], {}
    for track in tracks:
        for entry, v in values.items():
            eps = (agent_episodes(v) if v.ndim == 2 else
                   [episode("", 20_000 + k, x) for k, x in enumerate(v)])
            for ep in eps:
                job = board_job(entry, ep["variant"], track, ep["seed"])
                jobs.append(job)
                records[job.key] = {**ep, "job": job.key}
    return leaderboard.assemble(jobs, records, {e: "model-free RL" for e, v in values.items()
                                                if v.ndim == 2})


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(1e-3, 10.0), min_size=2, max_size=6),
       st.floats(1e-3, 10.0), st.booleans())
def test_sorting_by_score_is_the_rank_order(levels, reference, on_board):
    """On any board the score (100 × S_ref / S) orders the rows exactly as the rank does,
    with the reference on the board or its anchor taken from another board."""
    rng = np.random.default_rng(0)
    values = {f"entry-{k}": level * rng.uniform(0.8, 1.2, 3) for k, level in enumerate(levels)}
    values["ppo"] = np.array(levels[:2])[:, None] * rng.uniform(0.9, 1.1, (2, 3))
    if on_board:
        values[REFERENCE] = reference * rng.uniform(0.8, 1.2, 3)
    board = board_of(values)
    leaderboard.add_scores(board, {"paper": {"entry": REFERENCE,
                                             "rmse_tracking_scaled": reference}})
    rows = board["tracks"]["paper"]
    by_score = sorted(rows, key=lambda e: (-rows[e]["score"], e))
    assert by_score == leaderboard.rank_order(rows)
    for s in rows.values():
        lo, hi = s["score_ci"]
        assert lo <= s["score"] <= hi
    anchor = board["score_anchors"]["paper"]["rmse_tracking_scaled"]
    assert anchor == (rows[REFERENCE]["rmse_tracking_scaled"] if on_board else reference)
    if on_board:
        assert rows[REFERENCE]["score"] == 100.0


def test_without_an_anchor_there_is_no_score():
    board = board_of({"zero": np.array([1.0, 1.2])})
    leaderboard.add_scores(board)
    assert board["tracks"]["paper"]["zero"]["score"] is None
    assert board["score_anchors"] == {} and board["overall"] == {}
    assert "| – |" in leaderboard.format_markdown(board)


def test_an_anchor_of_an_older_schema_is_not_used():
    """A committed board of schema 1 stores D4RL anchors (returns), one of schema 2 the
    whole-episode RMSE: neither is this version's headline."""
    old = {"tracks": {"paper": {}}, "score_anchors": {"paper": {"zero": 90.0,
                                                                "reference": 697.0}}}
    assert leaderboard.score_anchors_of(old, ["paper"]) == {}
    old["tracks"]["paper"]["mpc-incremental-point"] = {"rmse_true_scaled": 0.02}
    old["schema"] = 2
    assert leaderboard.score_anchors_of(old, ["paper"]) == {}
    new = {"schema": leaderboard.SCHEMA,
           "tracks": {"paper": {"mpc-incremental-point": {"rmse_tracking_scaled": 0.02}}}}
    assert leaderboard.score_anchors_of(new, ["paper"]) == {
        "paper": {"entry": "mpc-incremental-point", "rmse_tracking_scaled": 0.02}}


# ----------------------------------------------------------------------------- overall
def test_overall_is_the_iqm_of_per_run_scores_over_tracks():
    rng = np.random.default_rng(6)
    values = {REFERENCE: rng.uniform(0.015, 0.02, 6), "task-space-pd": rng.uniform(0.08, 0.1, 6),
              "ppo": rng.uniform(0.07, 0.1, (3, 6))}
    board = board_of(values, tracks=("paper", "heldout"))
    # A second track that differs: the reference twice as good there.
    for entry, eps in board["episodes"]["heldout"].items():
        if entry == REFERENCE:
            for ep in eps:
                ep["rmse_tracking"] = (np.array(ep["rmse_tracking"]) / 2).tolist()
        board["tracks"]["heldout"][entry] = leaderboard.summarize(
            eps, family=board["tracks"]["heldout"][entry]["family"], learned=entry == "ppo")
    leaderboard.add_scores(board)
    overall = board["overall"]
    assert set(overall) == set(values)
    for entry in values:
        rows = [board["tracks"][t][entry] for t in ("paper", "heldout")]
        refs = [board["tracks"][t][REFERENCE]["rmse_tracking_scaled"]
                for t in ("paper", "heldout")]
        scores = np.column_stack([100 * r / np.array(s["rmse_tracking_scaled_per_run"])
                                  for r, s in zip(refs, rows, strict=True)])
        assert scores.shape == ((3, 2) if entry == "ppo" else (6, 2))
        assert overall[entry]["iqm"] == pytest.approx(trim_mean(scores.ravel(), 0.25), rel=1e-12)
        assert overall[entry]["iqm_ci"] == list(stratified_bootstrap(scores, iqm))
        assert overall[entry]["n"] == scores.shape[0]
        assert overall[entry]["tracks"] == ["paper", "heldout"]
    assert overall["ppo"]["family"] == "model-free RL"
    assert overall["task-space-pd"]["family"] == "classical"
    md = leaderboard.format_markdown(board)
    assert "## Overall (IQM of the score over tracks)" in md
    assert "## Entries" not in md  # a board without descriptions has no such section
    board["meta"] = {"descriptions": {"ppo": "PPO (ppo, trained on X)", REFERENCE: "the ref",
                                      "task-space-pd": "a PD"}}
    md = leaderboard.format_markdown(board)
    entries = md[md.index("## Entries"):].splitlines()
    # By family in the legend's order: MPC, classical, model-free RL.
    assert entries[4:7] == [f"| {REFERENCE} | MPC | the ref |",
                            "| task-space-pd | classical | a PD |",
                            "| ppo | model-free RL | PPO (ppo, trained on X) |"]


def test_overall_leaves_out_an_entry_missing_from_a_track():
    board = board_of({REFERENCE: np.array([0.02, 0.03]), "zero": np.array([1.0, 1.1])},
                     tracks=("paper", "heldout"))
    del board["tracks"]["heldout"]["zero"]
    leaderboard.add_scores(board)
    assert list(board["overall"]) == [REFERENCE]


def test_overall_matrix_rejects_bad_arguments():
    with pytest.raises(ValueError, match="per_run"):
        leaderboard.overall_matrix([[0.1, 0.2], [0.1]], [0.1, 0.1])
    with pytest.raises(ValueError, match="per_run"):
        leaderboard.overall_matrix([[0.1, 0.0]], [0.1])
    with pytest.raises(ValueError, match="references"):
        leaderboard.overall_matrix([[0.1]], [0.1, 0.2])


# ----------------------------------------------------------------------------- families
def write_run(folder: Path, k: int = 1, **meta) -> Path:
    run = folder / f"PKMTrackRandomFiltered-v0_{k}"
    run.mkdir(parents=True)
    (run / "metadata.json").write_text(json.dumps(meta))
    return run


AGENT_FOLDERS = {
    "ppo": ({"algo": "ppo", "observation": "tracking_error"}, "model-free RL"),
    "ppo-filtered": ({"algo": "ppo", "observation": "filtered"}, "RL with estimator"),
    "ppo-lstm": ({"algo": "ppo_lstm", "observation": "tracking_error"}, "RL with memory"),
    "tqc-filtered": ({"algo": "tqc", "observation": "filtered"}, "RL with estimator"),
    "residual-ref": ({"algo": "residual_ref", "observation": "tracking_error"}, "residual RL"),
    "residual": ({"algo": "residual", "observation": "filtered"}, "residual RL"),
}


@pytest.fixture
def agent_folders(tmp_path):
    root = tmp_path / "agents"
    for name, (meta, _) in AGENT_FOLDERS.items():
        for k in (1, 2):
            write_run(root / name, k, timesteps=300_000, seed=k - 1, **meta)
    (root / "notes").mkdir()  # no runs: not an entry
    (root / "README.md").write_text("the agents")
    return root


def test_every_folder_with_runs_is_an_agent_with_its_family(agent_folders):
    found = leaderboard.discover_agents(agent_folders)
    assert sorted(found) == sorted(AGENT_FOLDERS)
    for name, (meta, family) in AGENT_FOLDERS.items():
        assert leaderboard.family_of(name, found) == family, name
        info = leaderboard.agent_summary(name, found[name])
        assert info == {"algo": meta["algo"], "observation": meta["observation"],
                        "timesteps": [300_000], "seeds": 2, "family": family,
                        "env_id": None, "env_kwargs": {}, "framework": "torch"}
        text = leaderboard.description(name, found)
        assert meta["algo"] in text and meta["observation"] in text
        assert "3e5 steps × 2 seeds" in text
    assert leaderboard.description("ppo", found).startswith("PPO (")  # the old label kept


def test_families_of_built_in_and_user_entries():
    assert leaderboard.family_of(REFERENCE) == "MPC"
    assert leaderboard.family_of("mpc-kalman") == "MPC"  # an old name
    assert leaderboard.family_of("computed-torque") == "classical"
    assert leaderboard.family_of("zero") == "floor"
    assert leaderboard.family_of("user:pkg.mod:make") == "user"
    assert leaderboard.family(f"{REFERENCE} (committed)") == "MPC"
    assert len({f.colour for f in families.FAMILIES}) == len(families.FAMILIES)
    assert len(set(families.LABELS)) == len(families.FAMILIES)


def test_a_run_copied_one_level_too_high_is_an_error_in_any_folder(tmp_path):
    (tmp_path / "tqc-filtered").mkdir()
    (tmp_path / "tqc-filtered" / "metadata.json").write_text("{}")
    with pytest.raises(ValueError, match="a run goes in a folder of its own"):
        leaderboard.discover_agents(tmp_path)


def test_an_agent_folder_named_like_a_built_in_entry_is_an_error(tmp_path):
    write_run(tmp_path / "mpc-kalman", algo="sac")  # an old built-in name
    with pytest.raises(ValueError, match="built-in entry"):
        leaderboard.discover_agents(tmp_path)


def test_runs_of_one_folder_must_share_the_configuration(tmp_path):
    write_run(tmp_path / "ppo", 1, algo="ppo", observation="tracking_error")
    write_run(tmp_path / "ppo", 2, algo="ppo", observation="filtered")
    found = leaderboard.discover_agents(tmp_path)
    with pytest.raises(ValueError, match="observation"):
        leaderboard.agent_summary("ppo", found["ppo"])


def test_an_agent_says_what_it_was_trained_on(tmp_path):
    for k in (1, 2):
        write_run(tmp_path / "crossq-filtered-sound", k, algo="crossq", observation="filtered",
                  env_id="PKMTrackRandomFiltered-v1", env_kwargs={"filter": "sound"},
                  framework="jax", timesteps=60_000)
        write_run(tmp_path / "ppo-heavy", k, algo="ppo", observation="tracking_error",
                  env_id="PKMTrackError-v1", env_kwargs={"mass_mismatch": 1.2},
                  timesteps=60_000)
    found = leaderboard.discover_agents(tmp_path)
    text = leaderboard.description("crossq-filtered-sound", found)
    assert "jax" in text
    assert ("trained on PKMTrackRandomFiltered-v1 (filter=sound): random references, the "
            "nominal machine (no randomised masses)") in text
    heavy = leaderboard.description("ppo-heavy", found)
    assert "the paper's reference, a machine changed by mass_mismatch" in heavy
    assert "torch" in heavy  # a run that does not record its framework trained with torch


@pytest.mark.parametrize("field, values", [("env_id", ["PKMTrackRandomError-v1",
                                                       "PKMTrackError-v1"]),
                                           ("env_kwargs", [{}, {"filter": "sound"}]),
                                           ("framework", ["torch", "jax"])])
def test_runs_of_one_folder_must_share_their_training(field, values, tmp_path):
    for k, value in enumerate(values, 1):
        write_run(tmp_path / "sac", k, algo="sac", observation="tracking_error",
                  **{field: value})
    found = leaderboard.discover_agents(tmp_path)
    with pytest.raises(ValueError, match=field):
        leaderboard.agent_summary("sac", found["sac"])


def test_the_command_line_ranks_every_agent_folder(agent_folders, tmp_path):
    """Agents of any folder name are entries of the board (jobs per run and seed), with
    their families in the summaries."""
    settings = leaderboard.parse(["--agents", str(agent_folders), "--out", str(tmp_path / "o"),
                                  "--tracks", "paper", "--episodes", "2"])
    assert set(AGENT_FOLDERS) <= set(settings.entries)
    assert {n: i["family"] for n, i in settings.agent_info.items()} == {
        n: f for n, (_, f) in AGENT_FOLDERS.items()}
    jobs = leaderboard.build_jobs(["ppo-lstm"], ["paper"], 2, settings.agents)
    assert [j.key for j in jobs] == [f"ppo-lstm/paper/PKMTrackRandomFiltered-v0_{k}-{s}"
                                     for k in (1, 2) for s in (20_000, 20_001)]
    records = {j.key: {**episode(j.variant, j.seed, 0.1), "job": j.key} for j in jobs}
    board = leaderboard.assemble(jobs, records, leaderboard.cli.families(settings))
    summary = board["tracks"]["paper"]["ppo-lstm"]
    assert summary["family"] == "RL with memory" and summary["unit"] == "training run"
    assert summary["n"] == 2


def test_a_retrained_agent_of_any_folder_is_evaluated_again(tmp_path):
    """The digest of a run's files decides whether its records are reused, for a folder
    outside the first campaign's names too."""
    agents, runs = tmp_path / "agents", tmp_path / "runs"
    run = write_run(agents / "ppo-lstm", algo="ppo_lstm")
    job = board_job("ppo-lstm", run.name, "paper", 20_000)
    record = runs / f"{job.key}.json"

    def cache():
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text("{}")

    cache()  # records without a digest: made from an unknown run, so stale
    assert leaderboard.forget_retrained_agents([job], runs, agents) == [f"ppo-lstm/{run.name}"]
    assert not record.exists()
    cache()
    assert leaderboard.forget_retrained_agents([job], runs, agents) == []  # unchanged
    assert record.exists()
    (run / "metadata.json").write_text(json.dumps({"algo": "ppo_lstm", "seed": 9}))
    assert leaderboard.forget_retrained_agents([job], runs, agents) == [f"ppo-lstm/{run.name}"]
    assert not record.exists()


def test_the_figure_has_one_colour_per_family(agent_folders):
    import matplotlib.pyplot as plt

    board = board_of({REFERENCE: np.array([0.02, 0.03]), "zero": np.array([1.0, 1.1]),
                      "ppo": np.array([[0.1, 0.1], [0.2, 0.2]])})
    leaderboard.add_scores(board)
    fig = leaderboard.plot(board)
    try:
        legend = fig.legends[0]
        labels = [t.get_text() for t in legend.get_texts()]
        assert labels == ["MPC", "floor", "model-free RL"]
        colours = {line.get_color() for ax in fig.axes for line in ax.get_lines()}
        assert len(colours) == 3
    finally:
        plt.close(fig)


def test_a_narrow_board_figure_labels_1_2_5_and_no_minor_ticks():
    """A --policy board spans less than a decade: its log axis is labelled at 1, 2 and 5 of
    the decade (0.01, 0.02, 0.05), never with matplotlib's crowded minor labels."""
    import matplotlib.pyplot as plt

    board = board_of({REFERENCE: np.array([0.009, 0.0095]), "zero": np.array([0.06, 0.07])})
    leaderboard.add_scores(board)
    fig = leaderboard.plot(board)
    try:
        ax = fig.axes[0]
        fig.canvas.draw()
        lo, hi = ax.get_xlim()
        shown = [t.get_text() for t in ax.get_xticklabels()
                 if lo <= t.get_position()[0] <= hi]
        assert {"0.01", "0.02", "0.05"} <= set(shown)
        assert not any(t.get_text() for t in ax.get_xminorticklabels())
    finally:
        plt.close(fig)


# ----------------------------------------------------------------------------- schema
def test_the_committed_board_checks_or_says_it_is_of_an_older_schema():
    """``--check``'s comparison of the committed board with its own episodes (as if every
    episode had been recomputed identically; recomputing them is ``--check`` itself): a
    board of this schema agrees in every number and line, one of an older schema fails with
    that said first — and never crashes."""
    path = REPO / "results" / "leaderboard.json"
    if not path.is_file():
        pytest.skip("no committed board")
    committed = json.loads(path.read_text())
    md = path.with_suffix(".md").read_text()
    expected, problems = leaderboard.committed_jobs(committed)
    assert problems == []
    stored = {r["job"]: r for es in committed["episodes"].values() for rs in es.values()
              for r in rs}
    agents = leaderboard.discover_agents(REPO / "results" / "agents")
    families = {n: leaderboard.agent_summary(n, runs)["family"] for n, runs in agents.items()}
    jobs = expected[::97]
    diffs = leaderboard.check(committed, md, jobs, {j.key: stored[j.key] for j in jobs}, 1e-7,
                              families)
    if committed.get("schema") == leaderboard.SCHEMA:
        assert diffs == []
    else:
        assert diffs[0].startswith("schema: the committed board has")
        assert not any("committed episodes" in d or "recomputed [" in d for d in diffs)
        assert all(len(d) < 400 for d in diffs)  # no section dumped whole


def test_a_model_card_does_not_change_the_digest_of_a_run(tmp_path):
    """``experiments.zoo cards`` writes README.md into run folders: the records stay valid;
    any other file's change makes them stale."""
    run = write_run(tmp_path / "agents" / "ppo", algo="ppo")
    before = leaderboard.agent_digest(run)
    (run / "README.md").write_text("# model card")
    assert leaderboard.agent_digest(run) == before
    (run / "model.zip").write_bytes(b"weights")
    assert leaderboard.agent_digest(run) != before
