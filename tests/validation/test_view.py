"""``ffsm view`` and the 3-D page: one self-contained file, every frame, the plant's geometry, a replay that
reproduces the report, renders in a headless browser without script errors (skipped without a browser)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from plant.collision import min_link_distance
from plant.dynamics import PlantState, kinematics
from plant.kinematics import arm_pose_B, quat_to_rotation
from plant.params import N_LINKS, PAPER_STARTS
from plant.potential import task_errors
from validation.harness import quat_to_rpy_deg
from validation.view import (
    TUBE_SIDES,
    RunHistory,
    ViewError,
    find_run,
    geometry,
    load_report,
    page_html,
    replay,
    rpy_deg_to_rotation,
)

pytest.importorskip("plotly", reason="the 3-D view needs plotly (the validate extra)")

STEPS = 40


def ffsm(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffsm", *args], capture_output=True, text=True, timeout=300, cwd=cwd,
                          env=env)


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A report of the first paper start, cut at ``STEPS`` steps (it times out: exit status 1)."""
    out = tmp_path_factory.mktemp("view") / "report.json"
    res = ffsm("validate", "--scenario", "paper", "--runs", "1", "--max-steps", str(STEPS), "--json", str(out))
    assert res.returncode == 1 and out.is_file(), res.stderr
    return out


@pytest.fixture(scope="module")
def page(report: Path) -> Path:
    out = report.parent / "page" / "run.html"
    res = ffsm("view", str(report), "--run", "table3-test1", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert f"wrote {out}" in res.stdout and f"({STEPS + 1} steps)" in res.stdout
    return out


class _Tags(HTMLParser):
    """Every tag with its attributes, and the text of every inline script."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.scripts: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))
        self._in_script = tag == "script"
        if self._in_script:
            self.scripts.append("")

    def handle_endtag(self, tag: str) -> None:
        if tag == "script":
            self._in_script = False

    def handle_data(self, data: str) -> None:
        if self._in_script:
            self.scripts[-1] += data


def _frames(text: str) -> list[dict]:
    start = text.index("Plotly.addFrames('ffsm-view', ") + len("Plotly.addFrames('ffsm-view', ")
    frames, _ = json.JSONDecoder().raw_decode(text[start:])
    return frames


def _layout(text: str) -> dict:
    """The layout argument of the page's ``Plotly.newPlot("ffsm-view", data, layout, config)``."""
    decoder = json.JSONDecoder()
    at = text.index('"ffsm-view",', text.index("Plotly.newPlot(")) + len('"ffsm-view",')
    _, end = decoder.raw_decode(text, re.compile(r"\s*").match(text, at).end())  # data
    layout, _ = decoder.raw_decode(text, re.compile(r"\s*").match(text, end + 1).end())
    return layout


def test_page_is_one_file_without_external_references_holding_every_frame(page: Path) -> None:
    assert sorted(p.name for p in page.parent.iterdir()) == ["run.html"]
    text = page.read_text(encoding="utf-8")
    parser = _Tags()
    parser.feed(text)
    refs = {k: v for _, attrs in parser.tags for k, v in attrs.items() if k in ("src", "href", "data", "poster")}
    assert not refs, f"the page's elements load {refs}"
    assert not [t for t, _ in parser.tags if t in ("link", "iframe", "img", "object", "embed", "base")]
    assert not re.search(r"url\(|@import", "".join(text[m.end():text.index("</style>", m.end())]
                                                    for m in re.finditer("<style", text)))
    plotly_js = max(parser.scripts, key=len)
    assert len(plotly_js) > 1_000_000 and "Plotly" in plotly_js[:5000]  # the library itself, inline
    frames = _frames(text)
    assert [f["name"] for f in frames] == [str(k) for k in range(STEPS + 1)]
    for f in frames:
        links = f["data"][1]
        assert len(links["x"]) == N_LINKS * (2 * TUBE_SIDES + 2)
    steps = _layout(text)["sliders"][0]["steps"]
    assert [s["args"][0] for s in steps] == [[str(k)] for k in range(STEPS + 1)]
    assert [b["label"] for b in _layout(text)["updatemenus"][0]["buttons"]] == ["▶ play", "❚❚ pause"]


def test_replay_reproduces_the_report_and_refuses_a_record_it_does_not(report: Path, tmp_path: Path) -> None:
    doc = load_report(report)
    summary, index = find_run(doc, "table3-test1")
    h = replay(summary, index)
    assert h.steps == STEPS + 1 and h.outcome == "timeout"
    np.testing.assert_allclose(h.joint_angles[0], PAPER_STARTS["table3-test1"])
    assert h.d_min.min() == pytest.approx(summary["records"][0]["min_link_distance_m"], abs=0)
    summary["records"][0]["final_d_et_m"] += 1e-9
    with pytest.raises(ViewError, match="does not reproduce the report .final_d_et_m"):
        replay(summary, index)
    bad = tmp_path / "tampered.json"
    doc["scenarios"][0] = summary
    bad.write_text(json.dumps(doc))
    res = ffsm("view", str(bad), "--run", "table3-test1", "--out", str(tmp_path / "x.html"))
    assert res.returncode == 2 and "does not reproduce the report" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.html").exists()


def test_find_run_names_what_is_there() -> None:
    doc = {"format": "ffsm.validation/1", "scenarios": [
        {"controller": "policy", "records": [{"label": "fig13"}]},
        {"controller": "gjm-dls", "records": [{"label": "fig13"}, {"label": "sec4.4"}]}]}
    assert find_run(doc, "fig13", "gjm-dls") == (doc["scenarios"][1], 0)
    assert find_run(doc, "sec4.4")[1] == 1
    with pytest.raises(ViewError, match="several controllers .policy, gjm-dls.; pick one with --controller"):
        find_run(doc, "fig13")
    with pytest.raises(ViewError, match="no run 'mc3' in the report; its runs are fig13, fig13, sec4.4"):
        find_run(doc, "mc3")
    with pytest.raises(ViewError, match="no run 'sec4.4' of controller 'policy'"):
        find_run(doc, "sec4.4", "policy")


def test_view_command_errors_are_one_line(report: Path, tmp_path: Path) -> None:
    notjson = tmp_path / "a.json"
    notjson.write_text("{")
    other = tmp_path / "b.json"
    other.write_text('{"format": "something else"}')
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    for args, expected in (
        ([str(notjson), "--run", "x"], "is not JSON"),
        ([str(other), "--run", "x"], "is not a validation report"),
        ([str(report), "--run", "mc0"], "--run: no run 'mc0' in the report; its runs are table3-test1"),
        ([str(tmp_path / "absent.json"), "--run", "x"], "absent.json"),
        ([str(report), "--run", "table3-test1", "--stride", "0"], "--stride"),
        ([str(report), "--run", "table3-test1", "--mujoco"], "--mujoco: "),
    ):
        res = ffsm("view", *args, env=env)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        assert res.stderr.startswith("ffsm view: error: ") and expected in res.stderr, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def _history(steps: int = 25) -> RunHistory:
    """A synthetic run from the first paper start to a configuration with two links 0.15–0.25 m apart
    (the barrier active), a turning base."""
    rng = np.random.default_rng(3)
    while True:
        end = rng.uniform(-np.pi, np.pi, 7)
        if 0.15 < float(min_link_distance(arm_pose_B(end).joint_positions)[0]) < 0.25:
            break
    s = np.linspace(0.0, 1.0, steps)[:, None]
    phi = (1 - s) * np.asarray(PAPER_STARTS["table3-test1"]) + s * end
    q = np.concatenate((np.cos(0.1 * s), np.sin(0.1 * s) * np.array([[0.6, 0.0, 0.8]])), axis=1)
    r0 = np.array([0.0, 0.0, 1.0]) + 0.01 * s * np.array([[1.0, -1.0, 0.5]])
    kin = kinematics(PlantState(r0, q, phi))
    tp, td = np.array([0.5, 1.6, 1.0]), np.array([0.0, 1.0, 0.0])
    d_et, a_et = task_errors(kin.ee_position, kin.ee_direction, tp, td)
    return RunHistory("synthetic", "paper", "policy", "timeout", 0.03, 0.03 * np.arange(steps), phi, r0,
                      quat_to_rotation(q), d_et, a_et, min_link_distance(kin.arm.joint_positions)[0], tp, td)


def test_geometry_is_the_plants_kinematics_in_the_inertial_frame() -> None:
    h = _history()
    g = geometry(h)
    q = np.concatenate((np.cos(0.1 * np.linspace(0, 1, h.steps))[:, None],
                        np.sin(0.1 * np.linspace(0, 1, h.steps))[:, None] * np.array([[0.6, 0.0, 0.8]])), axis=1)
    kin = kinematics(PlantState(h.base_position, q, h.joint_angles))
    np.testing.assert_allclose(g.joints, kin.joint_positions, atol=1e-12)
    np.testing.assert_allclose(g.link_rotations[:, -1, :, 1], kin.ee_direction, atol=1e-12)
    np.testing.assert_allclose(g.d_min, h.d_min, atol=1e-12)
    gap = np.linalg.norm(g.closest_points[:, 0] - g.closest_points[:, 1], axis=-1)
    np.testing.assert_allclose(gap, h.d_min, atol=1e-12)
    np.testing.assert_allclose(g.base_corners.mean(axis=1), h.base_position, atol=1e-12)


def test_trace_attitude_round_trips_through_roll_pitch_yaw() -> None:
    q = np.random.default_rng(0).normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(rpy_deg_to_rotation(quat_to_rpy_deg(q)), quat_to_rotation(q), atol=1e-12)


def test_closest_pair_is_highlighted_only_while_the_barrier_is_active() -> None:
    h = _history()
    frames = _frames(page_html(h))
    on = [f["data"][2]["visible"] for f in frames]
    assert on == [bool(d < 0.3) for d in h.d_min] and any(on) and not all(on)
    k = on.index(True)
    assert len(frames[k]["data"][2]["x"]) == 2 * (2 * TUBE_SIDES + 2) and "d = " in frames[k]["data"][3]["text"][1]


def _browser() -> str | None:
    for name in (os.environ.get("FFSM_BROWSER"), "chromium", "chromium-browser", "google-chrome", "chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


PROBE = """<script>(function poll(){var b=document.body;if(!b||!b.getAttribute('data-ffsm-rendered')){
return setTimeout(poll,50);}var gd=document.getElementById('ffsm-view');var fr=gd._transitionData._frames;
var seq=[fr[fr.length-1].name];for(var i=0;i<fr.length;i++){if(fr[i].data[2].visible){seq.push(fr[i].name);break;}}
Plotly.animate(gd,seq,{frame:{duration:0,redraw:true},transition:{duration:0},mode:'immediate'}).then(function(){
b.setAttribute('data-test-animated',String(seq.length));
b.setAttribute('data-test-canvases',String(document.querySelectorAll('.gl-container canvas').length));
},function(e){window.ffsmErrors.push('animate: '+e);});})();</script>"""
"""Added by the test: once the page is drawn, jump to its last frame and its first barrier-active frame."""


def _render(browser: str, page: Path) -> str:
    """The DOM after the page's scripts ran (no network: every host resolves to nothing)."""
    res = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                          "--enable-unsafe-swiftshader", "--host-resolver-rules=MAP * ~NOTFOUND",
                          "--virtual-time-budget=30000", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


def test_page_renders_in_a_headless_browser_without_script_errors(tmp_path: Path) -> None:
    browser = _browser()
    if browser is None:
        pytest.skip("no headless browser found (chromium, chromium-browser, google-chrome or FFSM_BROWSER)")
    h = _history()
    text = page_html(h)
    probe = tmp_path / "probe.html"
    probe.write_text(text[:text.rindex("</body>")] + PROBE + text[text.rindex("</body>"):], encoding="utf-8")
    dom = _render(browser, probe)
    html_tag = re.search(r"<html[^>]*>", dom)
    body = re.search(r"<body[^>]*>", dom)
    assert html_tag and "data-ffsm-errors" not in html_tag.group(0), html_tag
    assert body and f'data-ffsm-frames="{h.steps}"' in body.group(0), body
    assert 'data-test-animated="2"' in body.group(0) and 'data-test-canvases="0"' not in body.group(0), body
    # The test can fail: a page with an error is seen as one.
    broken = tmp_path / "broken.html"
    broken.write_text(text.replace("</body>", "<script>undefinedFunction();</script></body>", 1), encoding="utf-8")
    assert "undefinedFunction" in (re.search(r"<html[^>]*>", _render(browser, broken)) or [""])[0]


def test_mujoco_replay_states_put_the_end_effector_where_the_plant_does() -> None:
    mujoco = pytest.importorskip("mujoco", reason="the MuJoCo replay needs the mujoco extra")
    from plant.mjcf import mjcf_string
    from validation.view import mujoco_states

    h = _history()
    m = mujoco.MjModel.from_xml_string(mjcf_string())
    d = mujoco.MjData(m)
    tip = geometry(h).joints[:, N_LINKS]
    for k, qpos in enumerate(mujoco_states(h)):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site("end_effector").xpos, tip[k], atol=1e-12)


@pytest.mark.slow
def test_demo_writes_the_pages_of_the_paper_runs(tmp_path: Path) -> None:
    res = ffsm("demo", "--runs", "1", "--out", "demo", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    index = (tmp_path / "demo" / "view" / "index.html").resolve()
    assert f"3-D view of the paper's runs: {index}" in res.stdout
    pages = sorted(p.name for p in index.parent.glob("*.html") if p.name != "index.html")
    assert pages == sorted(f"{k}.html" for k in ("table3-test1", "table3-test2", "fig13", "sec4.4"))
    assert all(f'href="{p}"' in index.read_text() for p in pages)


def test_replay_follows_the_start_set_the_dispersion_and_the_runtime_settings_of_the_report() -> None:
    """A report made with a non-default start set, a dispersed Monte Carlo and changed runtime settings
    replays to the same records; left out of the replay, each of them changes the records."""
    from dataclasses import replace

    from runtime import RuntimeConfig
    from validation.campaign import CampaignOptions, run_campaign
    from validation.dispersion import Dispersion
    from validation.harness import LoopConfig

    loop = replace(LoopConfig(), max_steps=40)
    runtime = RuntimeConfig(uncertainty_kappa=1.0, noise_adapt_steps=0)
    opts = CampaignOptions(scenarios=("random", "montecarlo"), runs=2, seed=3, loop=loop, runtime=runtime,
                           starts="near-collision", dispersion=Dispersion(start_deg=10.0))
    summaries, _ = run_campaign(opts)
    for summary in json.loads(json.dumps(summaries)):
        assert summary["starts"] == "near-collision" and summary["runtime"]["uncertainty_kappa"] == 1.0
        replay(summary, 1)  # raises ViewError unless run 1's record is reproduced
        for dropped in ("starts",) if summary["scenario"] == "random" else ("dispersion", "runtime"):
            with pytest.raises(ViewError, match="does not reproduce the report"):
                replay({k: v for k, v in summary.items() if k != dropped}, 1)
