"""Prompt tokenizers behind one interface, and fixed-length tokenisation.

`ByteTokenizer` serves the small models trained from scratch (no vocabulary file to ship);
`SentencePieceTokenizer` reads the LLaMA `tokenizer.model` of a checkpoint directory, and
`OpenVLATokenizer` puts the instruction into OpenVLA's prompt template first. Batches carry ids
right-padded with 0 and a mask; id 0 may also be a real token (LLaMA's <unk>), which is why the
mask, not the id, says where the prompt is.

`load_tokenizer(processor, directory)` is the one place a run's `data.processor` becomes a
tokenizer: "bytes" (the sizes trained from scratch) or "openvla" (a converted LLaMA vocabulary).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np

PAD_ID = 0
MAX_PROMPT_LEN = 48  # byte-level tokens: the simulator prompts are ~45 characters
TOKENIZER_FILE = "tokenizer.model"
# OpenVLA's prompt (its HF model card and `PurePromptBuilder`), the instruction lower-cased as
# OpenVLA's RLDS loader does.
OPENVLA_PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
PROCESSORS = ("bytes", "openvla")


class Tokenizer(Protocol):
    vocab_size: int

    def encode(self, text: str) -> list[int]:
        """Token ids of `text`, beginning with the model's BOS token."""


@dataclasses.dataclass(frozen=True)
class ByteTokenizer:
    """UTF-8 bytes shifted by 3: 0 pad, 1 BOS, 2 EOS, 3..258 the byte values."""

    vocab_size: ClassVar[int] = 259
    bos_id: ClassVar[int] = 1
    eos_id: ClassVar[int] = 2
    offset: ClassVar[int] = 3

    def encode(self, text: str) -> list[int]:
        return [self.bos_id] + [b + self.offset for b in text.encode("utf-8")]

    def decode(self, ids) -> str:
        return bytes(int(i) - self.offset for i in ids if int(i) >= self.offset).decode("utf-8", errors="replace")


class SentencePieceTokenizer:
    """A SentencePiece model file (LLaMA's tokenizer.model); encode prepends BOS as LLaMA does."""

    def __init__(self, model_path):
        import sentencepiece

        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise FileNotFoundError(f"{self.model_path}: SentencePiece model not found; expected the "
                                    f"checkpoint's tokenizer.model")
        self._sp = sentencepiece.SentencePieceProcessor(model_file=str(self.model_path))
        self.vocab_size = int(self._sp.get_piece_size())
        self.bos_id = int(self._sp.bos_id())

    def encode(self, text: str) -> list[int]:
        return [self.bos_id] + list(self._sp.encode(text))

    def decode(self, ids) -> str:
        return self._sp.decode([int(i) for i in ids if int(i) != self.bos_id])


class OpenVLATokenizer(SentencePieceTokenizer):
    """OpenVLA's text side: the instruction in `OPENVLA_PROMPT`, SentencePiece ids *without* BOS.

    OpenVLA's sequence is BOS, the image patches, then the prompt's remaining ids; our VLA puts
    `config.bos_id` before the patches itself, so the prompt ids here start after it.
    """

    def encode(self, text: str) -> list[int]:
        return list(self._sp.encode(OPENVLA_PROMPT.format(instruction=text.lower())))


def file_sha256(path) -> str:
    """Hex SHA-256 of a file's bytes (a run records its tokenizer's, serving checks it)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_tokenizer(processor: str = "bytes", directory=None, sha256: str = "") -> Tokenizer:
    """The tokenizer of a run's `data.processor`: "bytes", or "openvla" from `directory`'s
    tokenizer.model, which must hash to `sha256` when one is given (the run's recorded tokenizer)."""
    if processor == "bytes":
        return ByteTokenizer()
    if processor != "openvla":
        raise ValueError(f"data.processor: got {processor!r}; expected one of {PROCESSORS}")
    if directory is None:
        raise ValueError("data.processor='openvla' needs the directory holding tokenizer.model")
    path = Path(directory) / TOKENIZER_FILE
    tokenizer = OpenVLATokenizer(path)
    if sha256 and file_sha256(path) != sha256:
        raise ValueError(f"{path}: wrong tokenizer: its sha256 is {file_sha256(path)[:16]}..., the run was "
                         f"trained with {sha256[:16]}... (data.tokenizer_sha256)")
    return tokenizer


def tokenize(tokenizer: Tokenizer, text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (ids int32 [max_len] right-padded with 0, mask bool [max_len]); too long is an error.

    Truncating would silently cut the instruction (the end of a prompt names the cube), so a
    prompt that does not fit raises instead.
    """
    ids = tokenizer.encode(text)
    if len(ids) > max_len:
        raise ValueError(f"prompt {text!r}: {len(ids)} tokens; expected at most max_prompt_len={max_len}")
    tokens = np.full(max_len, PAD_ID, np.int32)
    tokens[: len(ids)] = ids
    return tokens, np.arange(max_len) < len(ids)
