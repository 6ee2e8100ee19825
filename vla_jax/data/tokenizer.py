"""Prompt tokenizers behind one interface, and fixed-length tokenisation.

`ByteTokenizer` serves the small models trained from scratch (no vocabulary file to ship);
`SentencePieceTokenizer` reads the LLaMA `tokenizer.model` of a checkpoint directory. Batches
carry ids right-padded with 0 and a mask; id 0 may also be a real token (LLaMA's <unk>), which is
why the mask, not the id, says where the prompt is.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np

PAD_ID = 0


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


def load_tokenizer(checkpoint_dir=None) -> Tokenizer:
    """The byte tokenizer without a checkpoint; the checkpoint's tokenizer.model with one."""
    if checkpoint_dir is None:
        return ByteTokenizer()
    return SentencePieceTokenizer(Path(checkpoint_dir) / "tokenizer.model")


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
