"""Build a tiny (~1 M parameter) random-weight Qwen3-VL checkpoint for real-vLLM CPU tests.

Run with the vLLM env's python (it needs torch, transformers, tokenizers):

    "$HYPEREYES_VLLM_PYTHON" tests/vllm/build_checkpoint.py [--out DIR] [--force]

Default output: ${HYPEREYES_VLLM_CACHE:-$HOME/.cache/hypereyes}/tiny-qwen3-vl
Skips the build when DIR/hypereyes_recipe.json holds the same recipe hash
(sha256 of this file + torch/transformers/tokenizers versions). Prints the
checkpoint path as the last line ("HYPEREYES_TINY_QWEN3_VL=...").

What gets written (everything vLLM needs with HF_HUB_OFFLINE=1):
  config.json, generation_config.json, model.safetensors (bf16, seeded),
  tokenizer.json + tokenizer_config.json (byte-level BPE, vocab 2048, Qwen's
  14 special tokens at ids 0..13, <|im_end|> as EOS), chat_template.jinja
  (Qwen-style; image parts render as <|vision_start|><|image_pad|><|vision_end|>),
  processor config (Qwen2VLImageProcessor with patch 16 / merge 2 and a pixel
  cap so one image costs at most 64 LLM tokens), hypereyes_recipe.json.

Weights are random, so the model's text is noise; tests constrain it with
structured outputs (a regex for the action grammar) and check plumbing, token
accounting, caching and latency, never answer quality.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import random
import shutil
import sys
import tempfile
import time
from typing import Any

RECIPE_VERSION = 1
SEED = 1234

# Qwen2/Qwen3 special tokens, in Qwen's order (ids 0..13 here).
SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
VOCAB_SIZE = 2048

# Vision: patch 16, merge 2 -> one LLM token per 32x32 pixels.
PATCH = 16
MERGE = 2
MAX_IMAGE_TOKENS = 64
MAX_PIXELS = MAX_IMAGE_TOKENS * (PATCH * MERGE) ** 2  # 65,536 px (e.g. 256x256) -> <= 64 tokens
MIN_PIXELS = 4 * (PATCH * MERGE) ** 2  # 4,096 px (64x64) -> >= 4 tokens

# Qwen-style chat template. Content may be a string or a list of OpenAI-style
# parts; vLLM hands image parts to the template as {"type": "image"}, HF
# processors may pass {"type": "image_url", ...} or {"type": "image", "image": ...}.
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{%- if message.role == 'tool' -%}"
    "{%- if loop.first or messages[loop.index0 - 1].role != 'tool' -%}"
    "<|im_start|>user{{ '\\n' }}"
    "{%- endif -%}"
    "<tool_response>{{ '\\n' }}"
    "{%- else -%}"
    "<|im_start|>{{ message.role }}{{ '\\n' }}"
    "{%- endif -%}"
    "{%- if message.content is string -%}"
    "{{ message.content }}"
    "{%- elif message.content is not none -%}"
    "{%- for part in message.content -%}"
    "{%- if part is string -%}{{ part }}"
    "{%- elif part.type == 'text' -%}{{ part.text }}"
    "{%- elif part.type in ['image', 'image_url'] or 'image' in part or 'image_url' in part -%}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{%- elif part.type in ['video', 'video_url'] or 'video' in part -%}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- endif -%}"
    "{%- if message.role == 'tool' -%}"
    "{{ '\\n' }}</tool_response>"
    "{%- if loop.last or messages[loop.index0 + 1].role != 'tool' -%}"
    "<|im_end|>{{ '\\n' }}"
    "{%- else -%}"
    "{{ '\\n' }}"
    "{%- endif -%}"
    "{%- else -%}"
    "<|im_end|>{{ '\\n' }}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}<|im_start|>assistant{{ '\\n' }}{%- endif -%}"
)


def _split(text: str) -> list[str]:
    return text.split()


_WORDS = _split(
    "the a an of to in on for with by from and or not is are was be this that it as at "
    "image picture photo search text query result results answer question tool call reason "
    "find look web page crop zoom region object person car dog cat city map street building "
    "red blue green black white small large left right top bottom center name number date "
    "what where when who which how why does show shows about near first second third final "
    "input arguments text_search image_search crop_image visit fetch summary evidence source "
    "brand logo sign menu price store river mountain bridge tower museum park station"
)
_SYLLABLES = _split(
    "ba be bi bo bu ka ke ki ko ku la le li lo lu ma me mi mo mu na ne ni no nu ra re ri ro "
    "ru sa se si so su ta te ti to tu va ve vi vo vu za ze zi zo zu sh ch th st tr pl gr"
)


def recipe_hash() -> str:
    import tokenizers  # type: ignore[import-not-found,unused-ignore]
    import torch  # type: ignore[import-not-found,unused-ignore]
    import transformers  # type: ignore[import-not-found,unused-ignore]

    h = hashlib.sha256()
    h.update(pathlib.Path(__file__).read_bytes())
    h.update(
        f"{RECIPE_VERSION}|{torch.__version__}|{transformers.__version__}|{tokenizers.__version__}".encode()
    )
    return h.hexdigest()


def training_corpus() -> list[str]:
    rng = random.Random(SEED)
    pseudo = sorted(
        {"".join(rng.choice(_SYLLABLES) for _ in range(rng.randint(2, 4))) for _ in range(4000)}
    )
    lines = []
    for i in range(6000):
        words = [
            rng.choice(_WORDS) if rng.random() < 0.6 else rng.choice(pseudo)
            for _ in range(rng.randint(4, 16))
        ]
        s = " ".join(words)
        kind = i % 4
        if kind == 0:
            s = f"<reason>{s}</reason>"
        elif kind == 1:
            args = json.dumps({"input": [s]})
            s = f'<tool_call>{{"name": "text_search", "arguments": {args}}}</tool_call>'
        elif kind == 2:
            s = f"<answer>{s.capitalize()}. {rng.randint(0, 9999)}</answer>"
        else:
            x, y = rng.randint(0, 512), rng.randint(0, 512)
            s = f"{s.capitalize()}? {rng.randint(0, 100)}%, {rng.random():.3f}; (x={x}, y={y})"
        lines.append(s)
    return lines


def build_tokenizer() -> Any:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers  # type: ignore[import-not-found,unused-ignore]
    from transformers import PreTrainedTokenizerFast  # type: ignore[import-not-found,unused-ignore]

    tok = Tokenizer(models.BPE(unk_token=None, fuse_unk=False, byte_fallback=False))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    trainer = trainers.BpeTrainer(
        vocab_size=VOCAB_SIZE,
        min_frequency=1,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(training_corpus(), trainer=trainer)
    for i, t in enumerate(SPECIAL_TOKENS):
        assert tok.token_to_id(t) == i, (t, tok.token_to_id(t))
    if tok.get_vocab_size() != VOCAB_SIZE:
        raise SystemExit(
            f"tokenizer vocab is {tok.get_vocab_size()}, expected {VOCAB_SIZE}; enlarge the corpus"
        )
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=SPECIAL_TOKENS[1:2] + SPECIAL_TOKENS[3:],
        model_max_length=32768,
        clean_up_tokenization_spaces=False,
        chat_template=CHAT_TEMPLATE,
    )
    return fast


def build_processor(tokenizer: Any) -> Any:
    from transformers import Qwen2VLImageProcessor, Qwen3VLProcessor, Qwen3VLVideoProcessor  # type: ignore[import-not-found,unused-ignore]

    image_processor = Qwen2VLImageProcessor(
        patch_size=PATCH,
        temporal_patch_size=2,
        merge_size=MERGE,
        size={"shortest_edge": MIN_PIXELS, "longest_edge": MAX_PIXELS},
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )
    video_processor = Qwen3VLVideoProcessor(
        patch_size=PATCH,
        temporal_patch_size=2,
        merge_size=MERGE,
        size={"shortest_edge": MIN_PIXELS, "longest_edge": MAX_PIXELS * 4},
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        max_frames=8,
    )
    return Qwen3VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )


def build_model(tokenizer: Any) -> Any:
    import torch  # type: ignore[import-not-found,unused-ignore]
    from transformers import GenerationConfig, Qwen3VLConfig, Qwen3VLForConditionalGeneration  # type: ignore[import-not-found,unused-ignore]

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    head_dim = 32
    config = Qwen3VLConfig(
        text_config=dict(
            vocab_size=VOCAB_SIZE,
            hidden_size=128,
            intermediate_size=256,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=head_dim,
            hidden_act="silu",
            max_position_embeddings=32768,
            rms_norm_eps=1e-6,
            rope_parameters={
                "rope_type": "default",
                "rope_theta": 5_000_000.0,
                "mrope_section": [6, 5, 5],  # sums to head_dim // 2
                "mrope_interleaved": True,
            },
            attention_bias=False,
            tie_word_embeddings=False,
            bos_token_id=ids["<|endoftext|>"],
            eos_token_id=ids["<|im_end|>"],
            pad_token_id=ids["<|endoftext|>"],
            dtype="bfloat16",
        ),
        vision_config=dict(
            depth=2,
            hidden_size=64,
            intermediate_size=128,
            num_heads=4,
            in_channels=3,
            patch_size=PATCH,
            spatial_merge_size=MERGE,
            temporal_patch_size=2,
            out_hidden_size=128,  # = text hidden_size
            num_position_embeddings=256,  # 16x16 learned grid, interpolated
            deepstack_visual_indexes=[0],
            hidden_act="gelu_pytorch_tanh",
        ),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
        dtype="bfloat16",
    )
    torch.manual_seed(SEED)
    model = Qwen3VLForConditionalGeneration(config).to(torch.bfloat16).eval()
    model.generation_config = GenerationConfig(
        bos_token_id=ids["<|endoftext|>"],
        eos_token_id=[ids["<|im_end|>"], ids["<|endoftext|>"]],
        pad_token_id=ids["<|endoftext|>"],
    )
    return model


def file_digest(root: pathlib.Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "hypereyes_recipe.json":
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_out = (
        pathlib.Path(
            os.environ.get("HYPEREYES_VLLM_CACHE", pathlib.Path.home() / ".cache" / "hypereyes")
        )
        / "tiny-qwen3-vl"
    )
    ap.add_argument("--out", type=pathlib.Path, default=default_out)
    ap.add_argument("--force", action="store_true", help="rebuild even if the recipe hash matches")
    args = ap.parse_args()
    out: pathlib.Path = args.out.expanduser().resolve()

    t0 = time.monotonic()
    rh = recipe_hash()
    recipe_file = out / "hypereyes_recipe.json"
    if not args.force and recipe_file.exists():
        try:
            if json.loads(recipe_file.read_text()).get("recipe_hash") == rh:
                print(f"[build_checkpoint] up to date: {out} (recipe {rh[:12]})")
                print(f"HYPEREYES_TINY_QWEN3_VL={out}")
                return 0
        except (OSError, ValueError):
            pass

    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    import torch  # type: ignore[import-not-found,unused-ignore]

    torch.use_deterministic_algorithms(True)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=".tiny-qwen3-vl.", dir=out.parent))
    try:
        tokenizer = build_tokenizer()
        processor = build_processor(tokenizer)
        model = build_model(tokenizer)
        n_params = sum(p.numel() for p in model.parameters())
        model.save_pretrained(tmp, safe_serialization=True)
        processor.save_pretrained(tmp)
        # Sanity: the chat template renders an image part as the vision placeholder.
        rendered = tokenizer.apply_chat_template(
            [
                {
                    "role": "user",
                    "content": [
                        {"type": "image_url", "image_url": {"url": "x"}},
                        {"type": "text", "text": "hi"},
                    ],
                }
            ],
            tokenize=False,
            add_generation_prompt=True,
        )
        expected = (
            "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>hi<|im_end|>\n"
            "<|im_start|>assistant\n"
        )
        if rendered != expected:
            raise SystemExit(f"chat template renders {rendered!r}, expected {expected!r}")
        digest = file_digest(tmp)
        recipe = {
            "recipe_hash": rh,
            "recipe_version": RECIPE_VERSION,
            "seed": SEED,
            "parameters": n_params,
            "vocab_size": VOCAB_SIZE,
            "max_image_tokens": MAX_IMAGE_TOKENS,
            "max_pixels": MAX_PIXELS,
            "files_sha256": digest,
        }
        (tmp / "hypereyes_recipe.json").write_text(
            json.dumps(recipe, indent=2, sort_keys=True) + "\n"
        )
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(
        f"[build_checkpoint] built {out} in {time.monotonic() - t0:.1f}s: {n_params:,} parameters, "
        f"{len(digest)} files, recipe {rh[:12]}"
    )
    for name, sha in digest.items():
        print(f"[build_checkpoint]   {sha[:16]}  {name}")
    print(f"HYPEREYES_TINY_QWEN3_VL={out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
