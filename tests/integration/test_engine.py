"""The ReAct loop end to end: the engine in this process, policy-sim and the search adapter
(on the demo corpus, on a real Redis) as ASGI apps in the test's event loop
(`tests/integration/conftest.py`). The durable worker that hosts the engine is tested in
`test_worker.py`.

Process-level, where processes or sockets matter:
- `test_the_observation_is_byte_for_byte_the_protocols`: real policy-sim and adapter
  processes over real HTTP, the whole path once;
- `test_policy_unavailable_and_cancellation` and `test_a_failed_search_is_said_and_the_run_goes_on`:
  a policy or an adapter that is down is a closed port (connection refused);
- `test_a_region_whose_search_fails_is_said_and_the_others_are_searched`: an adapter process
  on the SerpAPI backend, since the fake SerpAPI (a process) fetches the crops back from the
  adapter's public URL.
"""

import asyncio
import gc
import re

import httpx
import pytest

from demo.mosaics import HERE, MOSAICS, Mosaic
from hypereyes_api import events
from hypereyes_api.runs import RunOptions
from hypereyes_harness.supervisor import free_port
from hypereyes_orchestrator.engine import RunAbandoned, RunHooks
from tests.conftest import AdapterFactory
from tests.integration.conftest import EngineFactory, SimFactory
from tests.policy_media import images_sent, spent

SEARCH_HUBBLE = (
    '<reason>more</reason><tool_call>{"name": "text_search", '
    '"arguments": {"input": ["Hubble"]}}</tool_call>'
)


def _set_event() -> asyncio.Event:
    event = asyncio.Event()
    event.set()
    return event


@pytest.mark.parametrize("mosaic", MOSAICS, ids=lambda m: m.file)
async def test_a_mosaic_is_searched_wide_in_one_round_then_read_in_one(
    mosaic: Mosaic, engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    image = (HERE / mosaic.file).read_bytes()
    result = await engine_for(await sim_app()).run(mosaic.question, [image])
    n = len(mosaic.pictures)
    assert result.status == "completed" and result.answer
    assert result.tool_rounds == 2
    assert result.tool_invocations == 2 * n  # n regions, then one query per entity found
    look, read, _ = result.trajectory
    assert [t.kind for t in result.trajectory] == ["tool_calls", "tool_calls", "answer"]
    regions = look.tools[0].searches
    assert [s.target for s in regions] == [f"img_{i}" for i in range(1, n + 1)]
    assert all(s.error is None and s.items > 0 for s in regions)
    assert len(read.tools[0].searches) == n
    assert result.images == 1 + n  # the mosaic and every crop, attached
    assert look.attached == [f"img_{i}" for i in range(1, n + 1)]
    assert look.observation is not None and look.observation.startswith("<tool_response>裁剪成功")
    assert look.finish_reason == "stop" and look.raw.endswith("</tool_call>")
    assert result.usage.prompt_tokens > 0 and result.usage.completion_tokens > 0
    assert result.latency_ms.total_ms >= result.latency_ms.policy_ms + result.latency_ms.tools_ms


async def test_the_observation_is_byte_for_byte_the_protocols(
    engine_for: EngineFactory, heuristic_sim: str, adapter: str
) -> None:
    """Over real processes and sockets: policy-sim and the adapter as `python -m`."""
    mosaic = MOSAICS[0]  # Eileen Collins beside Grace Hopper
    result = await engine_for(heuristic_sim, adapter).run(
        mosaic.question, [(HERE / mosaic.file).read_bytes()]
    )
    user = result.messages[3]
    assert [p["type"] for p in user["content"]] == ["image_url", "image_url", "text"]
    assert all(len(p["uuid"]) == 64 for p in user["content"][:2])  # vLLM cache keys
    text = user["content"][2]["text"]
    assert re.match(
        r"<tool_response>裁剪成功: img_1, img_2\n\n\[ img_1 图像搜索结果\]: \n"
        r"1\. 网页 1\. 相关性: \d\.\d\d 标题: Eileen Collins, NASA astronaut - official portrait\n"
        r" 内容: Official NASA portrait",
        text,
    )
    assert re.search(
        r"\n\n\[ img_2 图像搜索结果\]: \n1\. 网页 1\. 相关性: \d\.\d\d 标题: Grace Hopper", text
    )
    assert text.endswith(f"</tool_response>原始问题（Original Question）： {mosaic.question}")
    assert result.messages[0]["content"].startswith("You are a multimodal intelligent assistant")


async def test_each_image_goes_to_the_policy_once_then_by_uuid(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    mosaic = MOSAICS[0]  # two pictures: look (2 crops), read, answer
    image = (HERE / mosaic.file).read_bytes()
    sim = await sim_app()
    before = images_sent()
    lean = await engine_for(sim).run(mosaic.question, [image])
    # Turn 1 the mosaic; turn 2 the mosaic by uuid and the 2 crops; turn 3 all 3 by uuid.
    assert spent(before) == {"data": 3, "uuid": 4, "resends": 0}
    before = images_sent()
    full = await engine_for(sim, media_by_uuid=False).run(mosaic.question, [image])
    assert spent(before) == {"data": 1 + 3 + 3, "uuid": 0, "resends": 0}
    assert lean.status == full.status == "completed"
    assert [(t.raw, t.prompt_tokens) for t in lean.trajectory] == [
        (t.raw, t.prompt_tokens) for t in full.trajectory
    ]
    assert lean.messages == full.messages  # the conversation itself is the same


async def test_a_policy_that_lost_the_images_gets_them_again(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    """A policy-sim that keeps no image answers every turn that names one by uuid with
    vLLM's cache miss: each such turn is sent once more with the bytes, and the run ends
    as it would have."""
    mosaic = MOSAICS[0]
    image = (HERE / mosaic.file).read_bytes()
    expected = await engine_for(await sim_app()).run(mosaic.question, [image])
    forgetful = await sim_app(SIM_MM_CACHE_MB=0)
    before = images_sent()
    result = await engine_for(forgetful).run(mosaic.question, [image])
    assert spent(before) == {"data": 1 + 3 + 3, "uuid": 0, "resends": 2}
    assert result.status == "completed"
    assert [t.raw for t in result.trajectory] == [t.raw for t in expected.trajectory]


async def test_tool_budget_hints_and_exhaustion(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    sim = await sim_app([SEARCH_HUBBLE] * 4, "Keep searching?")
    result = await engine_for(sim).run(
        "Keep searching?", [], RunOptions(max_turns=6, max_tool_calls=2)
    )
    assert result.status == "budget_exhausted"
    assert result.tool_rounds == 2 and len(result.trajectory) == 3
    first, second = (
        m["content"][-1]["text"]
        for m in result.messages
        if m["role"] == "user" and isinstance(m["content"], list) and m is not result.messages[1]
    )
    assert first.endswith(
        "（System hint: you still have 1 tool call(s) remaining, please "
        "continue to output <reason>/<tool_call> or <answer>）"
    )
    assert "您不能再调用工具了" in second
    assert result.error == "the policy called a tool with no tool calls left"


async def test_a_malformed_turn_gets_one_repair(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    sim = await sim_app(["<reason>hmm</reason>", "<reason>ok</reason><answer>42</answer>"])
    repaired = await engine_for(sim).run("Q?", [])
    assert repaired.status == "completed" and repaired.answer == "42"
    assert [t.kind for t in repaired.trajectory] == ["malformed", "answer"]
    assert "neither an <answer> nor a <tool_call>" in repaired.messages[3]["content"]
    assert repaired.trajectory[0].observation == repaired.messages[3]["content"]

    sim = await sim_app(["<reason>hmm</reason>", "still nothing"])
    failed = await engine_for(sim).run("Q?", [])
    assert failed.status == "failed" and failed.error is not None
    assert failed.error.startswith("two malformed turns")


async def test_a_failed_search_is_said_and_the_run_goes_on(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    turns = [
        '<reason>r</reason><tool_call>{"name": "text_search", "arguments": {"input": ["x"]}}'
        "</tool_call>",
        "<reason>r</reason><answer>unknown</answer>",
    ]
    dead_adapter = f"http://127.0.0.1:{free_port()}"  # a closed port
    result = await engine_for(await sim_app(turns), dead_adapter).run("Q?", [])
    assert result.status == "completed"
    observation = result.messages[3]["content"][-1]["text"]
    assert "[查询词 1]: x 搜索结果:\n搜索失败: search adapter unreachable" in observation
    assert result.trajectory[0].tools[0].searches[0].error is not None


async def test_a_run_that_times_out_in_a_tool_round_keeps_the_turn_it_counted(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    """The policy gave the turn (its tokens were spent, its round begun): the result's
    trajectory has it, so its rounds, searches and usage are the trajectory's sums."""

    async def never_answer(reader: asyncio.StreamReader, _: asyncio.StreamWriter) -> None:
        await reader.read()  # until the client hangs up

    hole = await asyncio.start_server(never_answer, "127.0.0.1", 0)
    port = hole.sockets[0].getsockname()[1]
    turns = [SEARCH_HUBBLE, "<reason>r</reason><answer>unknown</answer>"]
    try:
        engine = engine_for(await sim_app(turns), f"http://127.0.0.1:{port}")
        result = await engine.run("Q?", [], RunOptions(timeout_s=1.0))
    finally:
        hole.close()
    assert result.status == "timeout"
    assert [t.raw for t in result.trajectory] == [SEARCH_HUBBLE]
    assert (result.tool_rounds, result.tool_invocations) == (1, 0)
    turn = result.trajectory[0]
    assert (result.usage.prompt_tokens, result.usage.completion_tokens) == (
        turn.prompt_tokens,
        turn.completion_tokens,
    )


async def test_unknown_tools_and_image_ids_are_observations_not_crashes(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    turns = [
        '<reason>r</reason><tool_call>{"name": "browse", "arguments": {}}</tool_call>',
        '<reason>r</reason><tool_call>{"name": "image_search", "arguments": {"image_id": "img_9"}}</tool_call>',
        "<reason>r</reason><answer>done</answer>",
    ]
    result = await engine_for(await sim_app(turns)).run("Q?", [])
    assert result.status == "completed" and result.tool_rounds == 2
    assert result.messages[3]["content"][-1]["text"] == "Error: Unknown tool name: browse"
    assert result.messages[5]["content"][-1]["text"].startswith("<tool_response>图片ID img_9 无效")


async def test_policy_unavailable_and_cancellation(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    closed_port = f"http://127.0.0.1:{free_port()}/v1"
    down = await engine_for(closed_port, retry_s=0.05).run("Q?", [])
    assert down.status == "failed" and down.error is not None and "unreachable" in down.error
    cancelled = await engine_for(await sim_app()).run("Q?", [], cancel=_set_event())
    assert cancelled.status == "cancelled" and cancelled.trajectory == []


async def test_hostile_arguments_become_failed_boxes_and_queries(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    area = '[[NaN, 0, 1, 1], [true, 0, 1, 1], [1e400, 0, 1, 1], "x", [0, 0, 0.5, 1]]'
    turns = [
        '<reason>r</reason><tool_call>{"name": "image_search", "arguments": '
        f'{{"image_id": "img_0", "area": {area}}}}}</tool_call>',
        '<reason>r</reason><tool_call>{"name": "text_search", "arguments": '
        '{"input": ["Eileen Collins", "\\ud800 lone", "' + "x" * 1500 + '"]}}</tool_call>',
        "<reason>r</reason><answer>done</answer>",
    ]
    sim = await sim_app(turns)
    result = await engine_for(sim).run("Q?", [(HERE / MOSAICS[0].file).read_bytes()])
    assert result.status == "completed"
    regions = result.messages[3]["content"][-1]["text"]
    assert regions.startswith(
        "<tool_response>裁剪成功: img_5  裁剪失败: img_1, img_2, img_3, img_4\n"
    )
    queries = result.trajectory[1].tools[0].searches
    assert [q.error is None for q in queries] == [True, True, False]  # only the long one fails
    assert queries[1].target.endswith(" lone") and "\ufffd" in queries[1].target
    queries[1].target.encode("utf-8")  # a lone surrogate would not encode
    assert result.tool_invocations == 1 + 2  # searched: one region, two queries


async def test_no_tool_round_on_the_last_turn(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    sim = await sim_app([SEARCH_HUBBLE] * 3)
    result = await engine_for(sim).run("Q?", [], RunOptions(max_turns=3, max_tool_calls=8))
    assert result.status == "budget_exhausted" and result.tool_rounds == 2
    last_observation = result.messages[-2]["content"][-1]["text"]
    assert "您不能再调用工具了" in last_observation


async def test_a_full_context_asks_for_the_answer(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    sim = await sim_app([SEARCH_HUBBLE, "<reason>r</reason><answer>now</answer>"])
    options = RunOptions(max_context_tokens=1024 + 4096, max_tokens_per_turn=1024)
    result = await engine_for(sim).run("Q?", [], options)
    assert result.status == "completed" and result.tool_rounds == 1
    first = result.trajectory[0].observation
    assert first is not None and "您不能再调用工具了" in first  # told to answer at once


async def test_a_region_whose_search_fails_is_said_and_the_others_are_searched(
    engine_for: EngineFactory,
    sim_app: SimFactory,
    start_adapter: AdapterFactory,
    serpapi_env: dict[str, str],
    fake_serpapi: str,
) -> None:
    """The adapter is a process: the fake SerpAPI fetches each crop from its public URL."""
    turns = [
        '<reason>r</reason><tool_call>{"name": "image_search", "arguments": {"image_id": '
        '"img_0", "area": [[0, 0, 0.5, 1], [0.5, 0, 1, 1]]}}</tool_call>',
        "<reason>r</reason><answer>one of them</answer>",
    ]
    _, adapter_url = start_adapter(**serpapi_env, SERPAPI_MAX_RETRIES=0)
    # The next upstream request fails: one of the two regions, whichever goes first.
    httpx.post(f"{fake_serpapi}/_control/config", json={"fail_next": 1}).raise_for_status()
    sim = await sim_app(turns)
    result = await engine_for(sim, adapter_url).run("Q?", [(HERE / MOSAICS[0].file).read_bytes()])
    assert result.status == "completed" and result.tool_invocations == 2
    searches = result.trajectory[0].tools[0].searches
    failed = [s for s in searches if s.error is not None]
    found = [s for s in searches if s.error is None]
    assert len(failed) == 1 and len(found) == 1 and found[0].items > 0
    observation = result.trajectory[0].observation or ""
    assert observation.startswith("<tool_response>裁剪成功: img_1, img_2")
    assert f"[ {failed[0].target} 图像搜索结果]: \n搜索失败: " in observation
    assert f"[ {found[0].target} 图像搜索结果]: \n1. " in observation


async def test_a_run_lost_while_its_worker_task_is_cancelled_leaves_no_unread_error(
    engine_for: EngineFactory, sim_app: SimFactory
) -> None:
    """A worker woken from a pause: at once, its heartbeat cancels the run's task (the run
    was taken over) and the run's next write is refused (RunAbandoned). The loop's error
    is read, not left for asyncio's "Task exception was never retrieved" (logged as ERROR
    for every run taken from a paused worker, before)."""
    unread: list[dict[str, object]] = []
    loop = asyncio.get_running_loop()
    loop.set_exception_handler(lambda _, context: unread.append(context))
    engine = engine_for(await sim_app([SEARCH_HUBBLE, "<reason>r</reason><answer>A</answer>"]))
    outer: list[asyncio.Task[object]] = []  # the worker's task for the run

    class Fenced(RunHooks):
        async def event(self, event: events.Event) -> None:
            if isinstance(event, events.ToolStarted):
                outer[0].cancel()  # the heartbeat's cancel …
                raise RunAbandoned("another worker took the run over")  # … and the write's

    try:
        outer.append(asyncio.create_task(engine.run("Q?", [], hooks=Fenced())))
        with pytest.raises((asyncio.CancelledError, RunAbandoned)):
            await outer[0]
        outer.clear()
        gc.collect()
        await asyncio.sleep(0)  # the loop reports unretrieved exceptions from a callback
    finally:
        loop.set_exception_handler(None)
    assert not [c for c in unread if "never retrieved" in str(c.get("message"))], unread
