"""The authoring studio in a real browser: headless Debian chromium driven by playwright.

One studio serves every test of the module (in this process, so tests can read each client's state);
a rig node with an in-memory backend answers pushes over real Zenoh on 127.0.0.1. Waits are bounded and
on DOM conditions; every browser test saves a screenshot under `test-artifacts/`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import profiles
from author.rig_client import RigClient
from author.studio.layout import LAYOUTS, all_names, laid_out
from author.studio.state import EditorState
from author.studio.worker import LatestWorker
from physics.errors import ProfileError, UserError
from profiles import Profile, wire

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"]
RIG = "studio-rig"
FIRST_RESULT_S = 240.0  # the first simulation compiles the physical model (tens of seconds on a loaded machine)
UI_S = 20.0  # anything the UI must show without a new compile


# ---------------------------------------------------------------------------------------------------- no browser


@pytest.mark.parametrize("kind", sorted(LAYOUTS))
def test_every_value_of_a_kind_has_exactly_one_place_in_its_layout(kind):
    placed = laid_out(kind)
    assert sorted(placed) == sorted(set(placed)), "a name is placed twice"
    assert set(placed) == set(all_names(kind))


def test_an_invalid_edit_changes_nothing_and_names_the_field():
    state = EditorState(profiles.resolve_profile("fwd-midsize"), "library fwd-midsize")
    before = state.profile
    with pytest.raises(ProfileError) as e:
        state.edit({"linkage.ratio": 50.0})
    assert "linkage.ratio" in str(e.value) and "outside [3, 10]" in str(e.value)
    assert state.profile is before and state.revision == 0
    state.edit({"linkage.ratio": 7.0})
    assert state.edited() == {"linkage.ratio": 7.0} and state.revision == 1


def test_stale_results_are_dropped():
    state = EditorState(profiles.resolve_profile("fwd-midsize"), "x")
    old = state.snapshot()
    state.edit({"linkage.ratio": 7.0})
    new = state.snapshot()
    assert state.accept_result(new.revision, new.epoch)
    assert not state.accept_result(old.revision, old.epoch)  # arrived late: older than what is shown
    state.replace_profile(profiles.resolve_profile("crisp-sport"), "library crisp-sport")
    assert not state.accept_result(new.revision + 5, new.epoch)  # a result of the profile closed since


def test_metrics_table_is_in_shift_quality_terms_with_the_spread_over_tooth_phases():
    from author.studio.plots import metrics_html
    from author.studio.simulation import SimResult, SimSettings
    from physics.metrics import METRIC_KEYS

    per_phase = {k: np.array([0.5, 1.0, 1.5]) for k in METRIC_KEYS}
    result = SimResult(
        SimSettings(phases=3), "1-2", {}, {k: 1.0 for k in METRIC_KEYS}, per_phase, np.zeros((2, 2)), 0.1
    )
    table = metrics_html(result)
    assert table.count("<tr data-metric=") == len(METRIC_KEYS)
    assert "mean over 3 tooth phases" in table and "min &ndash; max over 3 phases" in table
    sync_time = re.search(r'<tr data-metric="sync_time_s">(.*?)</tr>', table).group(1)
    assert "sync time" in sync_time and "1000" in sync_time and "500 &ndash; 1500" in sync_time and ">ms<" in sync_time


def test_sensitivity_table_names_the_parameters_that_matter_most():
    """Shown entries sorted by size, a central difference marked, chaotic ones counted, never printed."""
    from author.fit.sensitivities import Sensitivity
    from author.studio.fit_panel import sensitivity_html

    names = ["sync.cone_mu", "linkage.ratio", "inner.mass", "driveline.final_drive"]
    fd = np.array([[[-1.49, -1.5], [0.8, 0.81], [0.0, 0.0], [3.0, -9.0]]])
    result = Sensitivity(("sync_time_s",), names, np.array([0.2]), np.array([[-0.3, 0.1, 0.0, 4.0e7]]), fd)
    table = sensitivity_html(result, profiles.resolve_profile("fwd-midsize"), 1.0)
    row = re.search(r"<td[^>]*>sync_time_s</td>(.*?)</tr>", table).group(1)
    assert row.index("sync.cone_mu -1.50") < row.index("linkage.ratio +0.81&dagger;") < row.index("inner.mass +0.00")
    assert "driveline.final_drive" not in row and "(1 chaotic: not a number)" in row
    assert "nan" not in row.lower() and "e+07" not in row


def test_latest_worker_runs_the_newest_job_and_drops_the_backlog():
    started, release, done = threading.Event(), threading.Event(), []

    def job(n: int) -> None:
        if n == 0:
            started.set()
            assert release.wait(5.0)
        done.append(n)

    worker: LatestWorker[int] = LatestWorker("test-worker", job)
    worker.submit(0)
    assert started.wait(5.0)
    for n in range(1, 6):
        worker.submit(n)  # 1..4 are replaced while 0 runs
    release.set()
    assert worker.wait_idle(5.0)
    worker.close()
    assert done == [0, 5]


# ---------------------------------------------------------------------------------------------------- fixtures


class MemoryRig:
    """A `runtime.zenoh_rig.RigBackend` that keeps the active profile in memory and makes telemetry."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.active: Profile | None = None
        self.state = "RUNNING"
        self.faults: list[str] = []
        self._t0 = time.monotonic()
        self._next = 0

    def load_profile(self, profile: Profile) -> None:
        if profile.id == "refuse-me":
            raise UserError("this rig has not compiled that kind (restart the rig to add it)")
        with self._lock:
            self.active = profile

    def set_params(self, updates: dict[str, object]) -> Profile:
        with self._lock:
            if self.active is None:
                raise UserError("no active profile to change")
            self.active = self.active.with_values(updates, where="params")
            return self.active

    def active_profile(self) -> Profile | None:
        with self._lock:
            return self.active

    def status(self) -> dict:
        with self._lock:
            active = None if self.active is None else wire.ActiveProfile.of(self.active).to_dict()
            return {"state": self.state, "active": active, "faults": list(self.faults), "loop": {"ticks": self._next}}

    def read_telemetry(self) -> np.ndarray:
        with self._lock:
            end = int((time.monotonic() - self._t0) * 1000.0)
            seq = np.arange(self._next, max(end, self._next), dtype=np.uint64)
            self._next = max(end, self._next)
        rec = wire.empty_telemetry(len(seq))
        rec["seq"] = seq
        rec["time_s"] = seq * 1e-3
        rec["x_m"] = 0.05 * np.sin(2.0 * rec["time_s"])
        rec["force_x_N"] = 30.0 * np.sin(2.0 * rec["time_s"])
        rec["state"] = wire.RIG_STATES.index("RUNNING")
        return rec

    def estop(self, reason: str) -> None:
        with self._lock:
            self.state = "FAULT"
            self.faults.append(reason)

    def reset(self) -> None:
        with self._lock:
            self.state, self.faults = "RUNNING", []

    def reset_fault(self) -> str:
        with self._lock:
            if self.state != "FAULT":
                raise UserError(f"not in FAULT (state {self.state}): nothing to reset")
            self.state, self.faults = "RUNNING", []
            return "FAULT cleared"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="module")
def rig():
    from runtime.zenoh_rig import RigNode

    endpoint = free_endpoint()
    backend = MemoryRig()
    session = wire.open_session(wire.zenoh_config(listen=[endpoint]))
    with RigNode(session, RIG, backend, status_period_s=0.5) as node:
        yield endpoint, backend, node
    session.close()


@pytest.fixture(scope="module")
def studio(rig, tmp_path_factory):
    from author.studio import Studio

    endpoint, _, _ = rig
    s = Studio(
        host="127.0.0.1",
        port=0,
        zenoh_config=wire.zenoh_config(connect=[endpoint]),
        save_dir=tmp_path_factory.mktemp("saved"),
        warm_up=(("fwd-midsize", "robot"),),
    )
    yield s
    s.close()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def open_page(browser, url: str):
    context = browser.new_context(viewport={"width": 1280, "height": 860}, accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(UI_S * 1000)
    page.goto(url)
    page.locator(".sf-profile").wait_for(timeout=60_000)
    return page


def open_client(browser, studio):
    """A new page on the studio and its server-side session."""
    known = studio.client_ids()
    page = open_page(browser, studio.url)
    return page, studio.wait_session(known, UI_S)


@pytest.fixture
def client(browser, studio):
    page, session = open_client(browser, studio)
    yield page, session
    page.context.close()


def until(page, condition, what: str, timeout_s: float = UI_S) -> None:
    """Wait for a condition of the studio's server-side state (bounded; the page keeps running meanwhile)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
        page.wait_for_timeout(20)


def wait_drawn(page, session, timeout_s: float = FIRST_RESULT_S) -> None:
    """Until the newest revision of `session` is simulated and its status is on the page."""
    until(page, lambda: session.state.shown_revision == session.state.revision, "the newest edit drawn", timeout_s)
    page.wait_for_function(
        "(rev) => document.querySelector('.sf-plot-status')?.textContent.includes('revision ' + rev + ':')",
        arg=session.state.revision,
    )


def screenshot(page, name: str) -> None:
    """Save the page for the test log, once the studio has moved headless chromium's software-rendering notice
    into its panel."""
    ARTIFACTS.mkdir(exist_ok=True)
    page.locator(".mantine-Notification-root", has_text="Software WebGL").wait_for(state="detached")
    settle(page)
    page.screenshot(path=str(ARTIFACTS / f"studio_{name}.png"))


def tab(page, name: str) -> None:
    page.get_by_role("tab", name=name, exact=True).click()


def row(page, label: str):
    """The row of the control labelled `label` (viser puts the label and its input in one flex row)."""
    return page.locator(f"xpath=//label[normalize-space(.)={label!r}]").first.locator(
        "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
    )


def slider(page, label: str):
    """The thumb of the slider labelled `label`."""
    return row(page, label).locator("[role=slider]")


def move_slider(page, label: str, fraction: float) -> float:
    """Click the track of the slider labelled `label` at `fraction` of its length (the thumb jumps there, as
    when a user clicks or drags it) and return the value the slider shows. The mouse, not the arrow keys: a
    click reaches any value in one step (the arrow keys are tested on their own, at the end)."""
    thumb = slider(page, label)
    thumb.scroll_into_view_if_needed()
    settle(page)  # a folder that just opened is still sliding into place
    before = thumb.get_attribute("aria-valuenow")
    box = row(page, label).locator(".mantine-Slider-root").bounding_box()
    page.mouse.click(box["x"] + fraction * box["width"], box["y"] + 0.5 * box["height"])
    page.wait_for_function("([el, v]) => el.getAttribute('aria-valuenow') !== v", arg=[thumb.element_handle(), before])
    return float(thumb.get_attribute("aria-valuenow"))


def slider_box(page, label: str):
    """The number box next to the slider labelled `label`."""
    return row(page, label).locator("input[inputmode=decimal]")


def field(page, label: str):
    """The input of the text field or dropdown labelled `label`."""
    return row(page, label).locator("input").first


JS_PLOT_SIGNATURE = """(title) => {
    const plot = [...document.querySelectorAll('.uplot')].find(p => p.querySelector('.u-title')?.textContent === title);
    if (!plot) return null;
    const c = plot.querySelector('canvas');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let h = 0;
    for (let i = 0; i < d.length; i += 4) h = (h * 31 + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) % 1000000007;
    return h;
}"""


def settle(page) -> None:
    """Until no CSS animation or transition runs (a folder opening, a notification sliding in)."""
    page.wait_for_function("() => document.getAnimations().every(a => a.playState !== 'running')")


def open_folder(page, title: str) -> None:
    """Expand the folder titled `title` (the header, not a tab or a chart of the same name)."""
    page.locator(
        f"xpath=//*[contains(@class, 'mantine-Paper-root') and normalize-space(text())={title!r}]"
    ).first.click()
    settle(page)


def wait_value(locator, value: str) -> None:
    """Until the input `locator` shows `value`."""
    locator.page.wait_for_function("([el, v]) => el.value === v", arg=[locator.element_handle(), value])


def choose(page, label: str, option: str) -> None:
    """Pick `option` in the dropdown labelled `label`."""
    field(page, label).click()
    page.get_by_role("option", name=option, exact=True).click()


def metric(page, key: str) -> str:
    return page.locator(f".sf-metrics tr[data-metric='{key}'] .sf-value").inner_text()


# ---------------------------------------------------------------------------------------------------- browser


@pytest.mark.slow
def test_cli_serves_the_studio_on_the_port_it_reports(browser, tmp_path):
    """`shiftfeel author --port 0` prints the port it got; the page loads from it with every tab."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "author.cli",
            "author",
            "--port",
            "0",
            "--no-warm-up",
            "--connect",
            free_endpoint(),
            "--save-dir",
            str(tmp_path),
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = None
        deadline = time.monotonic() + 120.0
        lines = []
        while url is None:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "studio exited:\n" + "".join(lines)
            lines.append(line)
            found = re.search(r"shiftfeel studio at (http://127\.0\.0\.1:(\d+)) \(port (\d+)\)", line)
            if found:
                assert found.group(2) == found.group(3) != "0"
                url = found.group(1)
            assert time.monotonic() < deadline, "no URL within 120 s:\n" + "".join(lines)
        page = open_page(browser, url)
        for name in ("Profile", "Parameters", "Simulate", "Fit", "Rigs"):
            assert page.get_by_role("tab", name=name, exact=True).is_visible()
        assert page.locator(".sf-profile-id").inner_text() == "fwd-midsize"
        for title in ("Knob force and position", "Idler gear and countershaft speeds", "Force over knob travel"):
            assert page.locator(".u-title", has_text=title).count() == 1
        screenshot(page, "cli_page_loads")
        page.context.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_moving_a_slider_changes_the_force_curve_and_the_metrics(client):
    page, session = client
    wait_drawn(page, session)
    before_plot = page.evaluate(JS_PLOT_SIGNATURE, "Force over knob travel")
    before = {key: metric(page, key) for key in ("knob_travel_m", "peak_sync_force_N")}
    tab(page, "Parameters")
    shown = move_slider(page, "ratio", 0.7)  # 3..10: about 7.9
    assert 7.0 < shown < 9.0
    until(
        page,
        lambda: float(session.state.profile.parameters["linkage.ratio"]) == pytest.approx(shown),
        "the slider's value in the client's state",
    )
    wait_drawn(page, session, UI_S)
    page.wait_for_function(
        "([sig, title]) => (" + JS_PLOT_SIGNATURE + ")(title) !== sig", arg=[before_plot, "Force over knob travel"]
    )
    after = {key: metric(page, key) for key in before}
    assert float(after["knob_travel_m"]) > float(before["knob_travel_m"])  # a longer lever throws further
    assert after["peak_sync_force_N"] != before["peak_sync_force_N"]
    tab(page, "Profile")
    assert page.locator(".sf-profile-hash").get_attribute("title") == session.state.profile.content_hash
    screenshot(page, "slider_moves_curve")


def test_push_to_a_rig_shows_the_ack_and_the_rig_carries_the_hash(client, rig):
    page, session = client
    endpoint, backend, _ = rig
    tab(page, "Parameters")
    move_slider(page, "efficiency", 0.5)
    until(page, lambda: "linkage.efficiency" in session.state.edited(), "the edit in the client's state")
    expected = session.state.profile.content_hash
    tab(page, "Rigs")
    page.locator(".sf-rigs", has_text=RIG).wait_for()
    wait_value(field(page, "rig"), RIG)
    page.get_by_role("button", name="Push this profile").click()
    ack = page.locator(".mantine-Notification-root", has_text=f"{RIG}: accepted profile")
    ack.wait_for()
    assert expected[:12] in ack.inner_text()
    with RigClient.open(wire.zenoh_config(connect=[endpoint])) as rigs:
        status = rigs.wait_status([RIG], lambda s: s.active is not None and s.active.hash == expected, UI_S)
    assert status[RIG].active.hash == expected == backend.active_profile().content_hash
    page.locator(f".sf-rig-hash[data-rig='{RIG}']", has_text=expected[:12]).wait_for()
    screenshot(page, "push_ack")
    tab(page, "Profile")
    open_folder(page, "New, rename, save")
    field(page, "id").fill("refuse-me")
    page.get_by_role("button", name="Rename this profile").click()
    page.locator(".sf-profile-id", has_text="refuse-me").wait_for()
    tab(page, "Rigs")
    page.get_by_role("button", name="Push this profile").click()
    page.locator(".mantine-Notification-root", has_text="has not compiled that kind").wait_for()
    page.locator(".sf-reply-err", has_text=f"{RIG}: rejected").wait_for()
    assert backend.active_profile().id == "fwd-midsize"  # the rig kept what it had


def test_an_invalid_edit_shows_the_validators_message(client):
    page, session = client
    before = session.state.profile
    tab(page, "Parameters")
    open_folder(page, "Outer detent (knob travel)")
    knots = field(page, "knots [mm]")
    original = knots.input_value()
    values = original.split(", ")
    values[3], values[4] = values[4], values[3]  # knots out of order
    knots.fill(", ".join(values))
    knots.press("Enter")
    expected = "parameters.linkage.outer_detent_position: knots must strictly increase"
    page.locator(".sf-problems", has_text=expected).wait_for()
    page.locator(".mantine-Notification-root", has_text="knots must strictly increase").wait_for()
    assert session.state.profile is before
    page.wait_for_function("([el, text]) => el.value === text", arg=[knots.element_handle(), original])
    screenshot(page, "invalid_edit")


def test_two_clients_at_once_keep_their_own_state(browser, studio):
    first, a = open_client(browser, studio)
    second, b = open_client(browser, studio)
    try:
        assert a is not b and a.state is not b.state
        for page, label in ((first, "ratio"), (second, "efficiency")):
            tab(page, "Parameters")
            move_slider(page, label, 0.6)
        until(first, lambda: a.state.edited() and b.state.edited(), "both edits in their states")
        assert list(a.state.edited()) == ["linkage.ratio"] and list(b.state.edited()) == ["linkage.efficiency"]
        assert slider(second, "ratio").get_attribute("aria-valuenow") == "6"
        assert slider(first, "efficiency").get_attribute("aria-valuenow") == "0.85"
        for page, session in ((first, a), (second, b)):
            wait_drawn(page, session)
            tab(page, "Profile")
            assert page.locator(".sf-profile-hash").get_attribute("title") == session.state.profile.content_hash
        assert a.state.profile.content_hash != b.state.profile.content_hash
        assert metric(first, "knob_travel_m") != metric(second, "knob_travel_m")
        screenshot(first, "two_clients_first")
        screenshot(second, "two_clients_second")
    finally:
        first.context.close()
        second.context.close()


def test_a_running_fit_leaves_sliders_and_plots_responsive(client):
    """While a fit compiles and runs on its thread, an edit shows at once and its simulation is drawn; Stop keeps
    the best point, and accepting it keeps the edit made during the fit."""
    page, session = client
    wait_drawn(page, session)
    tab(page, "Fit")
    choose(page, "target", "rwd-sports")
    open_folder(page, "Free parameters")
    page.get_by_role("button", name="Free none").click()
    page.wait_for_function("(el) => !el.checked", arg=row(page, "linkage.ratio").locator("input").element_handle())
    for name in ("linkage.efficiency", "sync.cone_mu"):
        row(page, name).locator("input[type=checkbox]").set_checked(True, force=True)
    until(page, lambda: session.fit_panel.free_names() == ("linkage.efficiency", "sync.cone_mu"), "the free set")
    page.get_by_role("button", name="Run fit").click()
    until(page, lambda: session.fit_panel.running, "the fit started")
    tab(page, "Parameters")
    t0 = time.monotonic()
    move_slider(page, "ratio", 0.6)
    tab(page, "Profile")
    page.locator(".sf-edited[data-count='1']").wait_for(timeout=5_000)
    responded_s = time.monotonic() - t0
    wait_drawn(page, session, UI_S)
    assert session.fit_panel.running, "the fit ended before the check"
    assert responded_s < 5.0
    tab(page, "Fit")
    page.get_by_role("button", name="Stop").click()
    page.locator(".sf-fit-result").wait_for(timeout=FIRST_RESULT_S * 1000)
    assert "linkage.efficiency" in page.locator(".sf-fit-result").inner_text()
    screenshot(page, "fit_stopped")
    page.get_by_role("button", name="Accept fitted values").click()
    page.locator(".mantine-Notification-root", has_text="Fit accepted").wait_for()
    assert "linkage.ratio" in session.state.edited()


def test_a_behavioural_profile_edits_and_its_sensitivity_study_can_be_stopped(client):
    """Open a behavioural library profile: its own parameter layout, a slider that changes its force curve and
    sync metrics; then a sensitivity study started on it shows progress and Stop ends it."""
    page, session = client
    wait_drawn(page, session)
    tab(page, "Profile")
    choose(page, "library", "crisp-sport")
    page.get_by_role("button", name="Open library profile").click()
    until(page, lambda: session.state.profile.kind == "behavioural", "the behavioural profile opened")
    wait_drawn(page, session)
    before_plot = page.evaluate(JS_PLOT_SIGNATURE, "Force over knob travel")
    before = metric(page, "sync_impulse_Ns")
    tab(page, "Parameters")
    open_folder(page, "Sync")
    move_slider(page, "sync impulse [N s]", 0.8)
    until(page, lambda: session.state.profile.parameters["sync.impulse"] > 20.0, "the edited impulse")
    wait_drawn(page, session, UI_S)
    page.wait_for_function(
        "([sig, title]) => (" + JS_PLOT_SIGNATURE + ")(title) !== sig", arg=[before_plot, "Force over knob travel"]
    )
    assert float(metric(page, "sync_impulse_Ns")) > float(before)  # the hand now delivers a larger impulse
    screenshot(page, "behavioural_slider")
    tab(page, "Fit")
    open_folder(page, "Sensitivity study")
    page.get_by_role("button", name="Compute sensitivities").click()
    until(page, lambda: session.fit_panel.running, "the study started")
    page.get_by_role("button", name="Stop study").click()
    page.locator(".sf-study-status", has_text="study stopped").wait_for(timeout=FIRST_RESULT_S * 1000)
    until(page, lambda: not session.fit_panel.running, "the study thread ended")
    screenshot(page, "study_stopped")


def test_compare_shows_two_profiles_side_by_side(client):
    page, session = client
    wait_drawn(page, session)
    open_folder(page, "Compare")
    choose(page, "compare with", "rwd-sports")
    page.get_by_role("button", name="Compare with library profile").click()
    tab(page, "Compare")
    metrics = page.locator(".sf-compare-metrics")
    metrics.wait_for(timeout=FIRST_RESULT_S * 1000)
    assert metrics.locator("th", has_text="rwd-sports").count() == 1
    assert page.locator(".sf-compare-params tr").count() > 2  # the header and the values that differ
    page.locator(".sf-metrics th", has_text="rwd-sports").wait_for(state="attached")  # in the Shift tab
    screenshot(page, "compare")
    tab(page, "Simulate")
    page.get_by_role("button", name="Replay in 3D").click()
    until(page, lambda: session.scene.knob[0] > 0.01, "the 3D lever moving into the new gear")


def test_open_a_profile_file_download_it_and_a_bad_file_is_refused(client, tmp_path):
    page, session = client
    data = profiles.resolve_profile("fwd-midsize").to_dict()
    data["id"], data["name"] = "my-shift", "My shift"
    data["parameters"]["linkage.ratio"] = 7.0
    good = tmp_path / "my-shift.json"
    good.write_text(json.dumps(data))
    page.locator("input[type=file]").first.set_input_files(str(good))
    page.locator(".sf-profile-id", has_text="my-shift").wait_for()
    assert session.state.profile.parameters["linkage.ratio"] == 7.0
    open_folder(page, "New, rename, save")
    with page.expect_download() as download:
        page.get_by_role("button", name="Download JSON").click()
    assert download.value.suggested_filename == "my-shift.json"
    assert (
        profiles.parse_profile(Path(download.value.path()).read_bytes()).content_hash
        == session.state.profile.content_hash
    )
    data["parameters"]["linkage.ratio"] = 50.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    page.locator("input[type=file]").first.set_input_files(str(bad))
    page.locator(
        ".mantine-Notification-root", has_text="parameters.linkage.ratio: value 50 is outside [3, 10]"
    ).wait_for()
    assert session.state.profile.parameters["linkage.ratio"] == 7.0
    screenshot(page, "open_file")


def test_live_tweaks_telemetry_and_estop(client, rig):
    page, session = client
    endpoint, backend, node = rig
    tab(page, "Rigs")
    page.locator(".sf-rigs", has_text=RIG).wait_for()
    wait_value(field(page, "rig"), RIG)
    page.get_by_role("button", name="Push this profile").click()
    page.locator(".mantine-Notification-root", has_text=f"{RIG}: accepted profile").wait_for()
    row(page, "live parameter tweaks").locator("input[type=checkbox]").set_checked(True, force=True)
    row(page, "live telemetry (plots and 3D)").locator("input[type=checkbox]").set_checked(True, force=True)
    tab(page, "Parameters")
    move_slider(page, "ratio", 0.6)
    move_slider(page, "ratio", 0.65)
    until(
        page,
        lambda: (
            backend.active_profile().content_hash == session.state.profile.content_hash
            and "linkage.ratio" in session.state.edited()
        ),
        "the rig follows the edits",
    )
    tab(page, "Rig live")
    page.locator(".sf-live", has_text="records in the window").wait_for()
    until(page, lambda: abs(session.scene.knob[0]) > 1e-3, "the 3D lever follows the rig's lever")
    tab(page, "Rigs")
    page.get_by_role("button", name="E-STOP").click()
    page.locator(".mantine-Notification-root", has_text=f"{RIG} is in FAULT").wait_for()
    assert backend.state == "FAULT"
    screenshot(page, "estop")
    page.get_by_role("button", name="Reset FAULT").click()
    page.locator(".mantine-Notification-root", has_text=f"{RIG}: reset: FAULT cleared").wait_for()
    assert backend.state == "RUNNING"
    page.get_by_role("button", name="Reset FAULT").click()
    page.locator(".mantine-Notification-root", has_text="not in FAULT (state RUNNING)").wait_for()
    backend.reset()
    node.status_changed()


# ---------------------------------------------------------------------------------------------------- keys, notice

JS_HOLD_FRAMES = (
    "(n) => new Promise(done => { const step = k => k ? requestAnimationFrame(() => step(k - 1)) : done(); step(n); })"
)
"""Resolves after `n` animation frames: how long a held key is held (viser moves the camera once a frame)."""

JS_3D_VIEW = """() => {
    const views = [...document.querySelectorAll('canvas')].filter(c => !c.closest('.uplot'))
        .map(c => c.getBoundingClientRect()).filter(r => r.width > 0 && r.height > 0);
    return views.sort((a, b) => b.width * b.height - a.width * a.height)[0].toJSON();
}"""

JS_WEBGL_RENDERER = """() => {
    const gl = document.createElement('canvas').getContext('webgl2') || document.createElement('canvas').getContext('webgl');
    const info = gl && gl.getExtension('WEBGL_debug_renderer_info');
    return info ? String(gl.getParameter(info.UNMASKED_RENDERER_WEBGL)) : '';
}"""


def camera_pose(session) -> np.ndarray:
    camera = session.client.camera
    return np.concatenate([camera.position, camera.wxyz])


def hold_key(page, key: str, frames: int = 6) -> None:
    page.keyboard.down(key)
    page.evaluate(JS_HOLD_FRAMES, frames)
    page.keyboard.up(key)


def test_arrow_keys_on_a_focused_slider_move_the_slider_and_not_the_camera(client):
    """An arrow key held on a focused slider steps the slider, on a focused button it does nothing; the 3D
    camera stays where it was. With nothing focused (after a click on the 3D view) the same key still turns the
    camera."""
    page, session = client
    until(page, lambda: session.client.camera._state.update_timestamp > 0.0, "the page's first camera pose")
    tab(page, "Parameters")
    thumb = slider(page, "ratio")
    thumb.focus()
    before = float(thumb.get_attribute("aria-valuenow"))
    pose = camera_pose(session)
    hold_key(page, "ArrowLeft")
    stepped = float(thumb.get_attribute("aria-valuenow"))
    assert stepped < before
    until(
        page,
        lambda: float(session.state.profile.parameters["linkage.ratio"]) == pytest.approx(stepped),
        "the stepped value in the client's state",
    )
    tab(page, "Profile")
    page.get_by_role("button", name="Open library profile").focus()
    hold_key(page, "ArrowLeft")  # a focused button: nothing to step, and still not the camera's key
    tab(page, "Parameters")
    thumb.focus()
    hold_key(page, "ArrowRight")  # back: its update reaches the studio after every camera pose sent before it
    until(
        page,
        lambda: float(session.state.profile.parameters["linkage.ratio"]) == pytest.approx(before),
        "the slider stepped back in the client's state",
    )
    np.testing.assert_allclose(camera_pose(session), pose, atol=1e-9, err_msg="the camera moved")
    page.evaluate("() => document.activeElement.blur()")
    hold_key(page, "ArrowLeft")
    until(page, lambda: not np.allclose(camera_pose(session), pose, atol=1e-6), "the camera turning")
    screenshot(page, "arrow_keys_on_slider")


def test_the_software_rendering_notice_moves_off_the_3d_view_into_the_panel(client):
    """viser's "Software WebGL rendering detected" notice does not stay over the 3D view; its text is in the
    control panel's render note instead."""
    page, _ = client
    renderer = page.evaluate(JS_WEBGL_RENDERER).lower()
    if not any(word in renderer for word in ("swiftshader", "llvmpipe", "softpipe", "software")):
        pytest.skip(f"this browser renders WebGL on a GPU ({renderer or 'renderer unknown'}): no notice to place")
    note = page.locator(".sf-render-note")
    note.wait_for()
    assert note.inner_text().strip() == "3D view: Software WebGL rendering detected"  # one line, closed
    note.locator("summary").click()
    note.get_by_text("WebGL is running in software mode, not on your GPU", exact=False).wait_for()
    page.locator(".mantine-Notification-root", has_text="Software WebGL").wait_for(state="detached")
    view = page.evaluate(JS_3D_VIEW)
    box = note.bounding_box()
    assert box["x"] + box["width"] <= view["x"] + 1, "the note is over the 3D view"
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "studio_render_note.png"))
