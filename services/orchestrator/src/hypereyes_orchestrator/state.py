"""A run's state between turns: what a checkpoint holds, and how images come back from it.

A checkpoint stores no pixels. Input images live in the image store by sha256; a crop is
its parent's id and its box, cut again on resume (cropping and PNG encoding are
deterministic, so the rebuilt conversation is byte-identical and vLLM's caches still hit).
"""

from typing import Annotated, Literal

from PIL import Image
from pydantic import BaseModel, Field, PrivateAttr

from hypereyes.images import crop_box
from hypereyes_api.runs import RunOptions, TurnRecord, Usage


class Crop(BaseModel):
    parent: str
    box: Annotated[list[float], Field(min_length=4, max_length=4)]


class ImageRegistry(BaseModel):
    """`img_0…`: the run's images at full resolution, and how many are attached."""

    issued: int = 0
    """Ids handed out: a box that fails to crop takes one too."""
    attached: int = 0
    crops: dict[str, Crop] = Field(default_factory=dict)
    _images: dict[str, Image.Image] = PrivateAttr(default_factory=dict)

    def add(self, image: Image.Image | None, source: Crop | None = None) -> str:
        image_id = f"img_{self.issued}"
        self.issued += 1
        if image is not None:
            self._images[image_id] = image
            if source is not None:
                self.crops[image_id] = source
        return image_id

    def get(self, image_id: str) -> Image.Image | None:
        return self._images.get(image_id)

    def restore(self, inputs: list[Image.Image]) -> None:
        """Bring the pixels back after a checkpoint: the inputs, then every crop recut."""
        for number, image in enumerate(inputs):
            self._images[f"img_{number}"] = image
        for image_id, crop in sorted(self.crops.items(), key=lambda kv: int(kv[0][4:])):
            self._images[image_id] = crop_box(self._images[crop.parent], crop.box)


class RunState(BaseModel):
    """Everything a run has done so far; the next turn needs nothing else."""

    version: Literal[1] = 1
    """The checkpoint's layout: a worker refuses (fails the run) one it doesn't know."""
    question: str
    images: list[str]
    """The input images' sha256, in order: `img_0…`."""
    options: RunOptions
    trajectory: list[TurnRecord] = Field(default_factory=list)
    registry: ImageRegistry = Field(default_factory=ImageRegistry)
    usage: Usage = Field(default_factory=Usage)
    tool_rounds: int = 0
    invocations: int = 0
    repaired: bool = False
    context_tokens: int = 0
    """The conversation's length at the last turn: its prompt plus its completion."""
    out_of_context: bool = False
    queue_s: float = 0.0
    policy_s: float = 0.0
    tools_s: float = 0.0
    elapsed_s: float = 0.0
    """Time spent running (all attempts), up to the last checkpoint."""
