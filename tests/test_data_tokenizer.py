"""Tokenizers: byte-level ids, the SentencePiece wrapper on a tiny model trained here, fixed length."""

import numpy as np
import pytest

from vla_jax.data.tokenizer import ByteTokenizer, SentencePieceTokenizer, load_tokenizer, tokenize


def test_byte_tokenizer_ids_and_round_trip():
    tok = ByteTokenizer()
    assert tok.encode("Ab") == [1, ord("A") + 3, ord("b") + 3]
    assert tok.decode(tok.encode("pick up the red cube — é")) == "pick up the red cube — é"
    ids = tok.encode("\x00\x7f\u20ac")  # UTF-8 bytes 0x00, 0x7f, 0xe2 0x82 0xac
    assert ids == [1, 3, 0x7F + 3, 0xE2 + 3, 0x82 + 3, 0xAC + 3] and max(ids) < tok.vocab_size


def test_fixed_length_padding_and_mask():
    tokens, mask = tokenize(ByteTokenizer(), "hi", 6)
    np.testing.assert_array_equal(tokens, [1, ord("h") + 3, ord("i") + 3, 0, 0, 0])
    np.testing.assert_array_equal(mask, [True, True, True, False, False, False])
    assert tokens.dtype == np.int32 and mask.dtype == np.bool_
    with pytest.raises(ValueError, match="max_prompt_len=4"):
        tokenize(ByteTokenizer(), "hello", 4)


def test_load_tokenizer_default_and_missing_model(tmp_path):
    assert isinstance(load_tokenizer("bytes"), ByteTokenizer)
    with pytest.raises(FileNotFoundError, match="tokenizer.model"):
        load_tokenizer("openvla", tmp_path)
    with pytest.raises(ValueError, match="data.processor.*'bytes', 'openvla'"):
        load_tokenizer("gpt2", tmp_path)


def test_sentencepiece_from_a_checkpoint_folder(tmp_path):
    import sentencepiece

    corpus = ["pick up the red cube", "pick up the blue cube", "pass the red cube", "pass the blue cube",
              "hand the cube over", "take the cube from the hand"] * 20
    sentencepiece.SentencePieceTrainer.train(sentence_iterator=iter(corpus), model_prefix=str(tmp_path / "tokenizer"),
                                             vocab_size=40, model_type="bpe", bos_id=1, eos_id=2, unk_id=0, pad_id=-1)
    tok = SentencePieceTokenizer(tmp_path / "tokenizer.model")
    assert tok.vocab_size == 40
    ids = tok.encode("pick up the red cube")
    reference = sentencepiece.SentencePieceProcessor(model_file=str(tmp_path / "tokenizer.model"))
    assert ids == [1] + reference.encode("pick up the red cube")  # BOS first, as LLaMA
    assert tok.decode(ids) == "pick up the red cube"
    tokens, mask = tokenize(tok, "pass the blue cube", 24)
    assert mask.sum() == len(tok.encode("pass the blue cube")) and (tokens[~mask] == 0).all()
