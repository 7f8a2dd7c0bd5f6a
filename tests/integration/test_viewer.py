"""The run viewer in a real browser: Debian's Chromium, driven by Playwright, on the whole
stack as real processes. What the page draws is checked against the run's own JSON and
events; screenshots of finished runs are kept in `.artifacts/viewer/`."""

import base64
import json
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, ConsoleMessage, Page, expect, sync_playwright

from demo.mosaics import HERE, MOSAICS
from hypereyes_harness.procs import ROOT
from hypereyes_harness.stack import Stack, stack
from tests.balancer import Balancer


def _call(name: str, **arguments: Any) -> str:
    return f"<tool_call>{json.dumps({'name': name, 'arguments': arguments})}</tool_call>"


ARTIFACTS = Path(os.environ.get("HX_ARTIFACTS", ROOT / ".artifacts")) / "viewer"
MOSAIC = MOSAICS[0]  # two people: two regions, then two queries
TOO_LARGE = HERE / MOSAICS[1].file  # 182 kB, past the gateway's limit below
WAIT_MS = 30_000


RPM = 20
FAILING = "Which of these can't be cut or looked up?"
"""A question the policy answers from a script: a box that can't be cut beside one that
can, then a query too long to send beside one that isn't; every other, the heuristic."""
FAILING_TURNS = [
    "<reason>Search the left picture, and an empty box.</reason>"
    + _call("image_search", image_id="img_0", area=[[0, 0, 0.5, 1], [0.6, 0.6, 0.6, 0.6]]),
    "<reason>Look her up.</reason>"
    + _call("text_search", input=["Eileen Collins", "astronaut " * 120]),
    "<reason>Done.</reason><answer>Eileen Collins</answer>",
]


@pytest.fixture(scope="module")
def hx(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    script = tmp_path_factory.mktemp("sim") / "script.jsonl"
    script.write_text(json.dumps({"question": FAILING, "turns": FAILING_TURNS}) + "\n")
    # Turns slow enough to reload the page in the middle of a run.
    sim = {"SIM_TTFT_MS": "700", "SIM_SCRIPT": str(script)}
    with stack(sim_env=sim, GATEWAY_MAX_IMAGE_BYTES=150_000, GATEWAY_RATE_LIMIT_RPM=RPM) as up:
        yield up


@pytest.fixture(scope="module")
def network(hx: Stack) -> Iterator[Balancer]:
    """Between the browser and the gateway, a network that can be cut."""
    with Balancer([int(hx.gateway.rpartition(":")[2])]).running() as balancer:
        yield balancer


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.fail("Debian's chromium is not installed: `make chromium` installs it")
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=chromium, headless=True)
        yield launched
        launched.close()


@pytest.fixture
def page(browser: Browser, network: Balancer) -> Iterator[Page]:
    context = browser.new_context(base_url=network.url, viewport={"width": 1280, "height": 900})
    opened = context.new_page()
    problems: list[str] = []

    def seen(message: ConsoleMessage) -> None:
        if message.type == "error":  # a refused policy or a script error shows up here
            problems.append(message.text)

    opened.on("console", seen)
    opened.on("pageerror", lambda error: problems.append(str(error)))
    opened.goto("/")
    yield opened
    context.close()
    # The API's refusals the tests ask for are logged as failed loads; nothing else may be.
    assert not [p for p in problems if not p.startswith("Failed to load resource")], problems


def save_key(page: Page, key: str) -> None:
    page.fill("#api-key", key)
    page.click("#key-form button")
    expect(page.locator("#key-state")).to_have_text(
        "accepted by the gateway, and saved in this browser"
    )


def ask(page: Page, image: Path, question: str = MOSAIC.question) -> None:
    page.set_input_files("#image-file", str(image))
    page.fill("#question", question)
    page.click("#ask")


def run_id_of(page: Page) -> str:
    return str(page.evaluate("new URLSearchParams(location.hash.slice(1)).get('run')"))


def the_run(hx: Stack, run_id: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The run's JSON and its events, as the API gives them."""
    with httpx.Client(base_url=hx.gateway, headers=hx.headers(), timeout=30) as client:
        info = client.get(f"/v1/runs/{run_id}", params={"trajectory": "true"}).json()
        text = client.get(f"/v1/runs/{run_id}/events").text
    events = []
    for block in text.split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.splitlines() if ": " in line)
        if "data" in fields:
            events.append({"type": fields.get("event"), "data": json.loads(fields["data"])})
    return info, events


def test_a_run_is_drawn_box_by_box_with_its_crops_results_answer_and_cost(
    page: Page, hx: Stack
) -> None:
    save_key(page, hx.keys[0])
    ask(page, HERE / MOSAIC.file)
    expect(page.locator("#cost")).to_be_visible(timeout=WAIT_MS)
    info, events = the_run(hx, run_id_of(page))
    assert info["status"] == "completed"

    regions = [
        region
        for event in events
        if event["type"] == "tool.started"
        for region in event["data"]["regions"] or []
    ]
    assert len(regions) == len(MOSAIC.pictures)
    boxes = page.locator(".box")
    expect(boxes).to_have_count(len(regions))
    for region in regions:  # each box over the image where the model put it
        box = page.locator(f".box[data-image-id='{region['image_id']}']")
        expect(box).to_have_text(region["image_id"])
        frame = page.locator(".frame").first.bounding_box()
        drawn = box.bounding_box()
        assert frame is not None and drawn is not None
        x1, y1 = region["box"][:2]
        assert abs(drawn["x"] - (frame["x"] + x1 * frame["width"])) < 3
        assert abs(drawn["y"] - (frame["y"] + y1 * frame["height"])) < 3
        crop = page.locator(f".crop[data-image-id='{region['image_id']}']")
        expect(crop.locator("img.thumb")).to_have_js_property("complete", True)
        assert crop.locator("img.thumb").evaluate("img => img.naturalWidth") > 0
        expect(crop.locator(".result").first).to_be_visible()
    expect(page.locator(".results.pending")).to_have_count(0)
    queries = [q for e in events if e["type"] == "tool.started" for q in e["data"]["queries"] or []]
    expect(page.locator(".query")).to_have_count(len(queries))

    expect(page.locator("#answer p")).to_have_text(info["answer"])
    expect(page.locator("#asked")).to_have_text(MOSAIC.question)
    expect(page.locator("#cancel")).to_be_disabled()
    expected = {
        "status": info["status"],
        "prompt_tokens": info["usage"]["prompt_tokens"],
        "completion_tokens": info["usage"]["completion_tokens"],
        "tool_rounds": info["tool_rounds"],
        "tool_invocations": info["tool_invocations"],
        **{part: f"{round(ms)} ms" for part, ms in info["latency_ms"].items()},
    }
    for field, value in expected.items():
        expect(page.locator(f"#cost dd[data-field='{field}']")).to_have_text(str(value))
    expect(page.locator(".turn")).to_have_count(len(info["trajectory"]))
    with page.expect_download() as downloading:  # the run, as the API has it
        page.click("#download")
    saved = downloading.value
    assert saved.suggested_filename == f"{info['id']}.json"
    assert json.loads(Path(saved.path()).read_text()) == info
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=ARTIFACTS / "finished-run.png", full_page=True)
    page.set_viewport_size({"width": 390, "height": 844})  # a phone: nothing wider than it
    assert page.evaluate("document.documentElement.scrollWidth") <= 390
    ran, recents = (page.locator(s).bounding_box() for s in ("#run", "#recent"))
    assert ran is not None and recents is not None and ran["y"] < recents["y"]  # the run first
    page.screenshot(path=ARTIFACTS / "finished-run-phone.png", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 900})

    # The run is listed, and opened from the list it is drawn the same.
    page.click("#refresh")
    listed = page.locator(f"#recent button[data-run-id='{info['id']}']")
    expect(listed).to_have_text(MOSAIC.question)
    page.goto("/")
    page.locator(f"#recent button[data-run-id='{info['id']}']").click()
    expect(page.locator("#cost")).to_be_visible(timeout=WAIT_MS)
    expect(page.locator(".box")).to_have_count(len(regions))


def test_a_box_that_cant_be_cut_and_a_search_that_failed_are_shown_as_such(
    page: Page, hx: Stack
) -> None:
    save_key(page, hx.keys[0])
    ask(page, HERE / MOSAIC.file, FAILING)
    expect(page.locator("#cost")).to_be_visible(timeout=WAIT_MS)
    _, events = the_run(hx, run_id_of(page))
    (call,) = [e["data"] for e in events if e["type"] == "tool.started" and e["data"]["regions"]]
    good, bad = call["regions"]
    assert bad["error"] and not good["error"]
    expect(page.locator(".box")).to_have_count(1)  # the empty box has nothing to draw
    expect(page.locator(f".crop[data-image-id='{good['image_id']}'] img.thumb")).to_be_visible()
    failed = page.locator(f".crop.not-cut[data-image-id='{bad['image_id']}'] .failed")
    expect(failed).to_have_text(f"not cut: {bad['error']}")
    long_query = page.locator(".query").nth(1)
    expect(long_query.locator(".results .failed")).to_contain_text(
        "search failed: the query is over 1000 characters"
    )
    expect(page.locator(".query").first.locator(".result").first).to_be_visible()
    page.screenshot(path=ARTIFACTS / "failures.png", full_page=True)


def drawn_once(page: Page, hx: Stack) -> None:
    """Once the run finished: each turn, call and box on the page once, as the run has them."""
    expect(page.locator("#cost")).to_be_visible(timeout=WAIT_MS)
    info, events = the_run(hx, run_id_of(page))
    turns = page.locator(".turn").evaluate_all("items => items.map(i => i.dataset.turn)")
    assert turns == [str(n) for n in range(len(info["trajectory"]))]
    calls = [e for e in events if e["type"] == "tool.started"]
    expect(page.locator(".call")).to_have_count(len(calls))
    expect(page.locator(".box")).to_have_count(len(MOSAIC.pictures))
    expect(page.locator("#answer p")).to_have_text(info["answer"])


def test_a_reload_mid_run_resumes_and_draws_nothing_twice(page: Page, hx: Stack) -> None:
    save_key(page, hx.keys[0])
    ask(page, HERE / MOSAIC.file)
    expect(page.locator(".turn")).to_have_count(1, timeout=WAIT_MS)
    assert page.locator("#cost").is_hidden()  # the run is still going
    page.reload()
    # Resumed: the question it answers shown, and no other ask until it ends.
    expect(page.locator("#asked")).to_have_text(MOSAIC.question)
    expect(page.locator("#ask")).to_be_disabled()
    drawn_once(page, hx)
    expect(page.locator("#ask")).to_be_enabled()


def test_a_dropped_connection_resumes_after_the_last_event_drawn(
    page: Page, hx: Stack, network: Balancer
) -> None:
    save_key(page, hx.keys[0])
    ask(page, HERE / MOSAIC.file)
    expect(page.locator(".turn")).to_have_count(1, timeout=WAIT_MS)
    network.cut()  # the stream is reset mid-run, and the gateway can't be reached
    try:
        expect(page.locator("#status")).to_contain_text("connection lost; resuming after event")
    finally:
        network.mend()
    drawn_once(page, hx)


def test_an_image_is_picked_from_the_keyboard(page: Page) -> None:
    page.focus("#api-key")
    for _ in range(4):  # the key, its button, then the image's
        page.keyboard.press("Tab")
        if page.evaluate("document.activeElement.id") == "choose":
            break
    assert page.evaluate("document.activeElement.id") == "choose"
    with page.expect_file_chooser() as chooser:
        page.evaluate("1")  # a round trip: the browser intercepts the chooser from here on
        page.keyboard.press("Enter")
    chooser.value.set_files(str(HERE / MOSAIC.file))
    expect(page.locator("#preview")).to_be_visible()


DROP = """([data, how]) => {
  const bytes = Uint8Array.from(atob(data), (c) => c.charCodeAt(0));
  const files = new DataTransfer();
  files.items.add(new File([bytes], "two_people.jpg", { type: "image/jpeg" }));
  const event = how === "drop"
    ? new DragEvent("drop", { dataTransfer: files, bubbles: true, cancelable: true })
    : new ClipboardEvent("paste", { clipboardData: files, bubbles: true, cancelable: true });
  (how === "drop" ? document.getElementById("drop") : document).dispatchEvent(event);
}"""


def test_an_image_dropped_or_pasted_is_picked_and_a_url_is_asked_within_its_budgets(
    page: Page, hx: Stack
) -> None:
    data = base64.b64encode((HERE / MOSAIC.file).read_bytes()).decode()
    for how in ("drop", "paste"):
        page.evaluate("document.getElementById('preview').hidden = true")
        page.evaluate(DROP, [data, how])
        expect(page.locator("#preview")).to_be_visible()
    save_key(page, hx.keys[0])
    page.fill("#image-url", f"{hx.images}/{MOSAIC.file}")  # a URL instead of the file
    expect(page.locator("#preview")).to_be_hidden()
    page.click("summary")
    page.fill("#max-turns", "2")
    page.fill("#question", MOSAIC.question)
    page.click("#ask")
    expect(page.locator("#cost")).to_be_visible(timeout=WAIT_MS)
    info, _ = the_run(hx, run_id_of(page))
    assert len(info["trajectory"]) == 2  # the heuristic answers at its third turn
    expect(page.locator(".turn")).to_have_count(2)
    expect(page.locator("#status")).to_have_text(f"finished: {info['status']}")


def test_a_question_too_long_is_said_so_as_it_is_typed_and_not_asked(page: Page) -> None:
    page.fill("#question", "x" * 4001)  # the gateway's default limit is 4,000
    expect(page.locator("#question-length")).to_have_text(
        "4,001 characters: this gateway takes at most 4,000"
    )
    expect(page.locator("#ask")).to_be_disabled()
    page.fill("#question", "x" * 3500)
    expect(page.locator("#question-length")).to_have_text("3,500 of 4,000 characters")
    expect(page.locator("#ask")).to_be_enabled()
    page.fill("#question", "Who is this?")
    expect(page.locator("#question-length")).to_have_text("")


def test_a_file_that_is_no_image_is_refused_and_ask_says_so_before_asking_without_one(
    page: Page, hx: Stack, tmp_path: Path
) -> None:
    save_key(page, hx.keys[0])
    notes = tmp_path / "notes.txt"
    notes.write_text("not a picture")
    page.set_input_files("#image-file", str(notes))
    expect(page.locator("#error")).to_have_text("notes.txt is not an image: nothing is attached.")
    page.fill("#question", MOSAIC.question)
    page.click("#ask")
    expect(page.locator("#error")).to_contain_text("Ask again to ask without an image")
    assert run_id_of(page) in ("None", "")  # nothing was asked
    page.click("#ask")  # told once: now it asks, with no image
    expect(page.locator("#status")).to_contain_text("finished", timeout=WAIT_MS)
    info, _ = the_run(hx, run_id_of(page))
    assert info["images"] == 0


def test_a_follow_up_reuses_the_sessions_image_and_cancel_ends_a_run(page: Page, hx: Stack) -> None:
    save_key(page, hx.keys[0])
    ask(page, HERE / MOSAIC.file)
    expect(page.locator("#cost")).to_be_visible(timeout=WAIT_MS)
    first = run_id_of(page)
    expect(page.locator("#preview")).to_be_hidden()  # asked: the image is the session's
    page.check("#follow-up")
    page.fill("#question", "Which of them flew in space?")
    page.click("#ask")
    expect(page.locator(".turn")).to_have_count(1, timeout=WAIT_MS)
    assert run_id_of(page) != first
    page.click("#cancel")
    expect(page.locator("#status")).to_have_text("finished: cancelled", timeout=WAIT_MS)
    info, _ = the_run(hx, run_id_of(page))
    assert info["status"] == "cancelled"
    with httpx.Client(base_url=hx.gateway, headers=hx.headers()) as client:
        assert client.get(f"/v1/runs/{first}").json()["session_id"] == info["session_id"]
        again = client.get(f"/v1/runs/{info['id']}/images/img_0").content
    assert again == (HERE / MOSAIC.file).read_bytes()
    expect(page.locator("#cost dd[data-field='status']")).to_have_text("cancelled")


def test_the_apis_errors_are_shown_in_words(page: Page, hx: Stack) -> None:
    # A wrong key is refused when it is entered, and kept nowhere.
    page.fill("#api-key", "not-a-key")
    page.click("#key-form button")
    expect(page.locator("#key-state")).to_contain_text("The API key was refused")
    expect(page.locator("#key-state")).to_contain_text("it is not saved")
    assert page.evaluate("localStorage.getItem('hypereyes.apiKey')") is None
    ask(page, HERE / MOSAIC.file)
    expect(page.locator("#error")).to_contain_text("Enter an API key first")
    save_key(page, hx.keys[1])
    ask(page, TOO_LARGE)
    expect(page.locator("#error")).to_contain_text("the limit is 150,000")
    expect(page.locator("#cancel")).to_be_disabled()  # nothing runs: nothing to cancel
    save_key(page, hx.keys[2])
    page.set_input_files("#image-file", str(HERE / MOSAIC.file))
    page.fill("#question", MOSAIC.question)
    for _ in range(2 * RPM):  # each counts against the key's minute (then is refused)
        answer = httpx.post(f"{hx.gateway}/v1/ask", json={"question": ""}, headers=hx.headers(2))
        if answer.status_code == 429:
            break
    page.click("#ask")  # within the time the minute gives back one request
    expect(page.locator("#error")).to_contain_text(re.compile(r"\(try again in \d+ s\)"))
    page.fill("#run-id", "run_none")
    page.click("#open-form button")
    expect(page.locator("#error")).to_contain_text("no run 'run_none'")


def test_the_page_is_served_under_a_strict_content_security_policy(hx: Stack) -> None:
    page = httpx.get(f"{hx.gateway}/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    policy = page.headers["content-security-policy"]
    assert "script-src 'self'" in policy and "unsafe-inline" not in policy
    assert '<script type="module" src="/viewer/viewer.js">' in page.text
    assert (
        httpx.get(f"{hx.gateway}/viewer/viewer.js")
        .headers["content-type"]
        .startswith("text/javascript")
    )
    missing = httpx.get(f"{hx.gateway}/viewer/secrets.txt")
    assert missing.status_code == 404 and "no file" in missing.json()["error"]["message"]
    for icon in ("/favicon.ico", "/viewer/favicon.svg"):  # what browsers ask for, and the page
        served = httpx.get(f"{hx.gateway}{icon}")
        assert served.status_code == 200 and served.headers["content-type"] == "image/svg+xml"
        assert served.content.startswith(b"<svg ")
