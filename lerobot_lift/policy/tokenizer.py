"""Tokenizers: PaliGemma's by name (the default), or a small one built offline (``lift-tiny``).

PaliGemma's tokenizer is gated on the hub; tests and the sim need none of its vocabulary. ``lift-tiny``
is a deterministic WordPiece built in code: whole words for pi0.5's prompt template, the numbers 0-255
its state discretisation writes and the sim's task words, with single-character pieces as a fallback,
so any prompt tokenizes without unknown tokens. Its ids fit the ``dummy`` variant's 1024-entry table.
"""

from __future__ import annotations

import string
from functools import lru_cache

TINY_TOKENIZER_NAME = "lift-tiny"

_WORDS = [
    "task",
    "state",
    "action",
    "the",
    "a",
    "an",
    "of",
    "to",
    "into",
    "on",
    "onto",
    "in",
    "and",
    "with",
    "from",
    "at",
    "by",
    "for",
    "is",
    "it",
    "its",
    "then",
    "until",
    "fold",
    "towel",
    "corner",
    "first",
    "second",
    "grasp",
    "grasped",
    "insert",
    "book",
    "shelf",
    "slot",
    "push",
    "spine",
    "fully",
    "home",
    "place",
    "ring",
    "pole",
    "hanoi",
    "base",
    "seat",
    "seated",
    "lift",
    "lower",
    "move",
    "open",
    "close",
    "gripper",
    "release",
    "left",
    "right",
    "up",
    "down",
    "table",
    "cloth",
]


class TokenizerUnavailableError(OSError):
    """The configured tokenizer could not be loaded (gated, offline, or a wrong path)."""


@lru_cache(maxsize=1)
def build_tiny_tokenizer():
    """The ``lift-tiny`` tokenizer as a ``PreTrainedTokenizerFast`` (built in memory, no files)."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<unk>", "<bos>", "<eos>"]
    chars = list(string.ascii_lowercase + string.digits)
    pieces = specials + [str(n) for n in range(256)] + list(string.punctuation) + ["\n"]
    pieces += [w for w in _WORDS if w not in pieces] + [c for c in chars if c not in pieces]
    pieces += ["##" + c for c in chars]
    vocab = {tok: i for i, tok in enumerate(dict.fromkeys(pieces))}

    tok = Tokenizer(models.WordPiece(vocab=vocab, unk_token="<unk>", max_input_chars_per_word=64))
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFD(), normalizers.Lowercase(), normalizers.StripAccents()]
    )
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.WhitespaceSplit(),
            pre_tokenizers.Punctuation(),
            pre_tokenizers.Digits(individual_digits=False),
        ]
    )
    tok.post_processor = processors.TemplateProcessing(
        single="<bos> $A", pair="<bos> $A $B", special_tokens=[("<bos>", vocab["<bos>"])]
    )
    tok.decoder = decoders.WordPiece()
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<bos>",
        eos_token="<eos>",
        pad_token="<pad>",
        unk_token="<unk>",
        padding_side="right",
    )


def load_tokenizer(name: str):
    """``lift-tiny``, a local directory or a hub id; a failure says how to point at a local copy."""
    if name == TINY_TOKENIZER_NAME:
        return build_tiny_tokenizer()
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(name)
    except Exception as e:
        raise TokenizerUnavailableError(
            f"Could not load the tokenizer {name!r} ({type(e).__name__}: {e}).\n"
            "PaliGemma's tokenizer is gated on the Hugging Face hub: log in with access to it, or download it "
            "once and point LIFT at the directory with `--policy.text_tokenizer_name=/path/to/paligemma-tokenizer` "
            "(or the `tokenizer_name` of the `lift_tokenizer_processor` step in policy_preprocessor.json; "
            "checkpoints saved since LeRobot 0.7 carry their tokenizer in a `tokenizer/` folder). "
            f"For offline tests and the sim, `--policy.text_tokenizer_name={TINY_TOKENIZER_NAME}` uses the small "
            "tokenizer this package builds (with the `dummy` variant)."
        ) from e
