"""policy-sim's pieces: mosaic cells, stop strings and limits, token counts, latency model."""

import random

from PIL import Image

from hypereyes.openai_chat import ChatMessage, VLLMChatRequest
from hypereyes_policy_sim.latency import timing
from hypereyes_policy_sim.policies.grid import grid_cells
from hypereyes_policy_sim.settings import SimSettings
from hypereyes_policy_sim.simulator import cut
from hypereyes_policy_sim.tokens import image_tokens, prompt_tokens, text_tokens


def test_mosaic_cells_are_found_row_by_row() -> None:
    canvas = Image.new("RGB", (330, 220), "white")
    for i in range(6):  # 3 × 2 noisy cells of 100 px with 10 px gutters
        tile = Image.effect_noise((100, 100), 60)
        canvas.paste(tile, (10 + (i % 3) * 110, 10 + (i // 3) * 105))
    cells = grid_cells(canvas)
    assert len(cells) == 6
    assert cells[0] == (0.03, 0.045, 0.333, 0.5)
    assert cells[5][2] > 0.95 and cells[5][3] > 0.9


def test_a_photo_is_not_a_mosaic() -> None:
    assert grid_cells(Image.effect_noise((300, 200), 50)) == []
    assert grid_cells(Image.new("RGB", (50, 50), "white")) == []


def request(**fields: object) -> VLLMChatRequest:
    return VLLMChatRequest.model_validate(
        {"model": "m", "messages": [{"role": "user", "content": "q"}], **fields}
    )


def test_stop_strings_and_token_limits_cut_like_vllm() -> None:
    turn = "<reason>r</reason><tool_call>{}</tool_call> trailing"
    stops = ["</tool_call>", "</answer>"]
    assert cut(turn, request(stop=stops, include_stop_str_in_output=True)) == (
        "<reason>r</reason><tool_call>{}</tool_call>",
        "stop",
    )
    assert cut(turn, request(stop=stops)) == ("<reason>r</reason><tool_call>{}", "stop")
    assert cut(turn, request(max_tokens=2)) == ("<reason>", "length")
    text, finish = cut(turn, request(max_completion_tokens=2))
    assert (text, finish) == ("<reason>", "length")
    # The stop that completes first wins, whatever the list order; empty stops are ignored.
    assert cut("abcd", request(stop=["cd", "bc"]))[0] == "a"
    assert cut("abcd", request(stop=["", "zz"]))[0] == "abcd"


def test_token_counts_are_the_documented_approximation() -> None:
    assert text_tokens("abcd") == 1 and text_tokens("abcde") == 2
    assert image_tokens(1024, 1024) == 1024 and image_tokens(1, 1) == 1
    assert image_tokens(1280, 960) == 40 * 30  # 32×32 px per token
    messages = [
        ChatMessage(role="system", content="x" * 40),
        ChatMessage(role="user", content="hi"),
    ]
    assert prompt_tokens(messages) == (4 + 10) + (4 + 1)


def test_the_latency_model() -> None:
    settings = SimSettings(
        SIM_TTFT_MS=100, SIM_PREFILL_MS_PER_1K=50, SIM_ITL_MS=10, SIM_CONCURRENCY_SLOWDOWN=0.5
    )
    alone = timing(settings, prompt_tokens=2000, running=1, rng=random.Random(0))
    assert (round(alone.ttft_s, 6), round(alone.itl_s, 6)) == (0.2, 0.01)
    crowded = timing(settings, prompt_tokens=2000, running=3, rng=random.Random(0))
    assert round(crowded.ttft_s, 6) == 0.4  # × (1 + 0.5 · 2 others)
    jittery = SimSettings(SIM_TTFT_MS=100, SIM_JITTER=0.2)
    draws = [timing(jittery, 0, 1, random.Random(i)).ttft_s for i in range(200)]
    assert 0.08 <= min(draws) < 0.09 and 0.11 < max(draws) <= 0.12
