"""scripts/report.py: published results come from final-instance JSON, and the docs match them."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import report  # noqa: E402


def rows(test_seed=report.FINAL_TEST_SEED, toil_ok=(1, 1, 1, 0), nearest_ok=(1, 0, 0, 0)):
    from toil.benchmarking import add_paired_statistics

    def row(name, algo, ok, gen):
        return {"name": name, "algo": algo, "domain": "airplane", "setting": "observable", "learner": None,
                "n_train": 30, "test_seed": test_seed, "instance_success": list(ok), "n_success": sum(ok),
                "n_test": len(ok), "success_rate": sum(ok) / len(ok), "oracle_calls": 30, "training_time_s": 1.0,
                "generation_time_s": gen, "generation_time_median_s": gen, "command": "python scripts/benchmark.py x"}
    out = [row("trajopt", "trajopt", (1, 1, 1, 1), 0.1), row("toil", "toil", toil_ok, 1e-4),
           row("nearest", "nearest", nearest_ok, 1e-5)]
    return add_paired_statistics(out)


def test_collect_refuses_development_instances(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "benchmark.json").write_text(json.dumps(rows(test_seed=1)))
    with pytest.raises(report.ReportError, match="not the final instances"):
        report.collect([run], tmp_path / "results")
    assert not (tmp_path / "results").exists()


def test_collect_and_render_a_final_benchmark(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "benchmark.json").write_text(json.dumps(rows()))
    (dst,) = report.collect([run], tmp_path / "results")
    assert dst.name == "benchmark-airplane-observable.json" and dst.read_bytes() == (run / "benchmark.json").read_bytes()
    doc = report.results_markdown(tmp_path / "results")
    assert "0.75 [" in doc and "(3/4)" in doc and "McNemar p vs TOIL" in doc and "nearest" in doc
    block = report.headline_block(tmp_path / "results")
    assert "look-up table 0.25" in block and "within noise of the table" in block
    readme = report.readme_with_block(f"top\n{report.BEGIN}\nold\n{report.END}\nbottom\n", block)
    assert readme.startswith("top\n") and readme.endswith("bottom\n") and "old" not in readme


def test_a_table_that_wins_is_named_as_winning():
    toil = {"success_rate": 0.5}
    nearest = {"success_rate": 0.9, "p_vs_toil": 0.001}
    assert report.verdict(toil, nearest, "the table").startswith("BEHIND the table by 40.0 points")


def test_the_repository_docs_match_its_results():
    out = subprocess.run([sys.executable, "scripts/report.py", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150


def adaptive_rows(toil_ok=(1, 1, 1, 0), lcb=0.6):
    out = rows(toil_ok=toil_ok)
    toil = next(r for r in out if r["name"] == "toil")
    toil.update(certified_success_lcb=lcb, certificate_level=0.975, certificate_confidence=0.95,
                certificate_n_tasks=40, certificate_n_success=38, certificate_stream=[0, 6, 1],
                target_success=0.6, explored_fresh_tasks=20, max_oracle_calls=15)
    for r in out:
        r["command"] = "python scripts/benchmark.py algo.coverage=adaptive"
    return out


def test_an_adaptive_benchmark_is_published_beside_the_paper_loops(tmp_path):
    for name, data in (("paper", rows()), ("adaptive", adaptive_rows())):
        run = tmp_path / name
        run.mkdir()
        (run / "benchmark.json").write_text(json.dumps(data))
        report.collect([run], tmp_path / "results")
    assert {p.name for p in (tmp_path / "results").iterdir()} - {report.LEDGER} == {
        "benchmark-airplane-observable.json", "adaptive-airplane-observable.json"}
    doc = report.results_markdown(tmp_path / "results")
    assert "lower bound of 0.600" in doc and "38/40" in doc and "at least the certified bound" in doc
    block = report.headline_block(tmp_path / "results")
    assert "certified lower bound 0.600" in block and "agrees with the bound" in block


def test_a_domain_whose_default_is_the_adaptive_loop_publishes_its_benchmark():
    data = adaptive_rows()
    for r in data:
        r["command"] = "python scripts/benchmark.py domain=manip"
    assert report.published_kind("benchmark", data) == "benchmark"
    assert report.published_kind("benchmark", adaptive_rows()) == "adaptive"


def test_a_final_success_below_the_certificate_is_called_out(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "benchmark.json").write_text(json.dumps(adaptive_rows(toil_ok=(1, 0, 0, 0), lcb=0.6)))
    report.collect([run], tmp_path / "results")
    assert "CONTRADICTS the bound" in report.headline_block(tmp_path / "results")
    assert "BELOW the certified bound" in report.results_markdown(tmp_path / "results")


def robustness_rows():
    def row(level, method, ok, n=None):
        ok = list(ok)
        return {"domain": "airplane", "setting": "observable", "test_seed": report.FINAL_TEST_SEED, "level": level, "method": method,
                "n_test": len(ok), "n_success": sum(ok), "success_rate": sum(ok) / len(ok),
                "p_vs_toil": None if method == "toil" else 0.01, "toil_on_same_instances": n,
                "disturbance": {"wind_std": 0.1}, "replan_every": 5, "command": "python scripts/robustness.py x"}
    return [row(0.0, "toil", (1, 1, 1, 1)), row(0.0, "nearest", (1, 1, 1, 0)),
            row(1.0, "toil", (1, 1, 1, 0)), row(1.0, "nearest", (1, 0, 0, 0)), row(1.0, "mpc", (1, 1), n=2)]


def test_a_robustness_sweep_is_published_and_names_the_level_where_the_table_falls(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "robustness.json").write_text(json.dumps(robustness_rows()))
    (dst,) = report.collect([run], tmp_path / "results")
    assert dst.name == "robustness-airplane-observable.json"
    doc = report.results_markdown(tmp_path / "results")
    assert "| 1 | 0.75" in doc and "(TOIL 2/2 on these)" in doc and "every 5 steps" in doc
    block = report.headline_block(tmp_path / "results")
    assert "at level 1 (the lowest above 0 where the table is at most 0.6) TOIL 0.75" in block
    assert "start's frame" not in block


def test_the_registered_table_stands_beside_toil_in_the_headline_and_the_table(tmp_path):
    rows = robustness_rows()
    registered = {**next(r for r in rows if r["level"] == 1.0 and r["method"] == "nearest"),
                  "method": "nearest_registered", "n_success": 3, "success_rate": 0.75, "p_vs_toil": 1.0}
    run = tmp_path / "run"
    run.mkdir()
    (run / "robustness.json").write_text(json.dumps(rows + [registered]))
    report.collect([run], tmp_path / "results")
    block = report.headline_block(tmp_path / "results")
    assert "the table's plan in the start's frame 0.75" in block and "TOIL is within noise of it" in block
    assert "look-up table, in the start's frame" in report.results_markdown(tmp_path / "results")


def scaling_rows():
    def row(k, name, outcome, calls, lcb=None):
        n = sum(outcome)
        r = {"domain": "airplane", "setting": "observable", "test_seed": report.FINAL_TEST_SEED, "k": k, "name": name, "algo": name,
             "uncertain": ["speed", "gain", "wind_x"][:k], "scaling_params": ["speed", "gain", "wind_x"],
             "n_test": len(outcome), "n_success": n, "success_rate": n / len(outcome), "oracle_calls": calls,
             "training_time_s": 12.0, "p_vs_toil": None if name == "toil" else 0.03,
             "command": "python scripts/scaling.py instances=final"}
        if name == "toil":
            r.update(certified_success_lcb=lcb, calls_vs_k1=calls / 5)
        return r
    return [row(1, "toil", (1, 1, 1, 1), 5, 0.97), row(1, "nearest", (1, 1, 0, 0), 5),
            row(3, "toil", (1, 1, 1, 0), 20, 0.9), row(3, "nearest", (1, 0, 0, 0), 20), row(3, "dagger", (0,) * 4, 300)]


def test_a_scaling_sweep_is_published_with_the_largest_k_in_the_headline(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "scaling.json").write_text(json.dumps(scaling_rows()))
    (dst,) = report.collect([run], tmp_path / "results")
    assert dst.name == "scaling-airplane-observable.json"
    doc = report.results_markdown(tmp_path / "results")
    assert "## More uncertain parameters" in doc and "| 3 | 0.75" in doc and "(bound 0.900)" in doc
    assert "300 calls" in doc and "speed, gain, wind_x" in doc
    block = report.headline_block(tmp_path / "results")
    assert "with k = 3 (speed, gain, wind_x) TOIL 0.75" in block and "4.0x its 5 at k = 1" in block
    assert "look-up table with the same 20 calls 0.25" in block


def test_a_selection_at_scale_bench_is_published_per_k(tmp_path):
    def row(K, method, p99, same=True):
        return {"command": "python scripts/bench_policy.py --only-scale --instances final", "domain": "airplane",
                "setting": "observable", "test_seed": report.FINAL_TEST_SEED, "K": K, "path": f"compiled/{method}", "p50_us": 9.0,
                "mean_us": 10.5, "p99_us": p99, "p50_fastest_pass_us": 8.0, "p99_fastest_pass_us": p99 - 4.0,
                "cpu_mean_us": 11.0, "n_steps": 1000, "passes": 5, "uncovered_steps": 3,
                "same_controls_as_brute_force": same, "load_average_1min": 0.9}
    run = tmp_path / "run"
    run.mkdir()
    (run / "bench_policy_scale.json").write_text(json.dumps([row(1000, "brute_force", 98.0), row(1000, "indexed", 19.5),
                                                             row(10000, "brute_force", 963.7), row(10000, "indexed", 24.5)]))
    (dst,) = report.collect([run], tmp_path / "results")
    assert dst.name == "bench_policy_scale-airplane-observable.json"
    doc = report.results_markdown(tmp_path / "results")
    assert "## Selection at scale" in doc and "--instances final" in doc
    assert "| 10,000 | indexed | 9.0 | 10.5 | 24.5 | 20.5 | 11.0 | yes | 0.9 |" in doc
    assert doc.index("| 1,000 | brute_force") < doc.index("| 10,000 | indexed")


def test_a_timing_table_names_the_cpu_its_rows_were_measured_on(tmp_path):
    from toil.benchmarking import machine_description

    machine = machine_description()
    assert machine["cpu_model"] and machine["logical_cpus"] >= 1
    row = {"command": "python scripts/bench_policy.py --only-scale --instances final", "domain": "airplane",
           "setting": "observable", "test_seed": report.FINAL_TEST_SEED, "K": 1000, "path": "compiled/indexed", "p50_us": 9.0,
           "mean_us": 10.5, "p99_us": 19.0, "p50_fastest_pass_us": 8.0, "p99_fastest_pass_us": 15.0,
           "cpu_mean_us": 11.0, "n_steps": 1000, "passes": 5, "uncovered_steps": 3,
           "same_controls_as_brute_force": True, "load_average_1min": 0.9}
    older = "\n".join(report.selection_scale_section("airplane", "observable", [row]))
    assert "measured on" not in older  # rows written before the field: no claim about their machine
    newer = "\n".join(report.selection_scale_section("airplane", "observable", [{**row, **machine}]))
    assert f"measured on {machine['cpu_model']}, {machine['logical_cpus']} logical CPUs" in newer


def test_every_publication_is_a_ledger_line_and_the_docs_count_them(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "benchmark.json").write_text(json.dumps(rows()))
    report.collect([run], tmp_path / "results")
    doc = report.results_markdown(tmp_path / "results")
    assert f"test_seed={report.FINAL_TEST_SEED}) published 1 time (" in doc
    (run / "benchmark.json").write_text(json.dumps([{**r, "command": "python scripts/benchmark.py y"} for r in rows()]))
    report.collect([run], tmp_path / "results")
    ledger = report.read_ledger(tmp_path / "results")
    assert [e["row"] for e in ledger] == ["benchmark-airplane-observable"] * 2
    assert ledger[0]["result"] == {"toil": "3/4", "nearest": "1/4"} and ledger[0]["test_seed"] == report.FINAL_TEST_SEED
    assert report.looks(tmp_path / "results", "benchmark-airplane-observable", report.FINAL_TEST_SEED) == (2, True)
    assert "published 2 times; the configuration changed between publications" in report.results_markdown(tmp_path / "results")


def test_collect_refuses_an_earlier_final_set(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "benchmark.json").write_text(json.dumps(rows(test_seed=report.EARLIER_FINAL_SEEDS[0])))
    with pytest.raises(report.ReportError, match="not the final instances"):
        report.collect([run], tmp_path / "results")


def test_a_disturbed_benchmark_is_published_beside_the_undisturbed_one(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    data = [{**r, "command": "python scripts/benchmark.py domain.disturbance.level=1.5"} for r in rows()]
    (run / "benchmark.json").write_text(json.dumps(data))
    (dst,) = report.collect([run], tmp_path / "results")
    assert dst.name == "disturbed-airplane-observable.json"
    assert "**Disturbed at level 1.5, airplane observable**" in report.headline_block(tmp_path / "results")
    assert "every test episode disturbed at level 1.5" in report.results_markdown(tmp_path / "results")
