"""Tokenizers in Hugging Face `tokenizer.json` form, so the server needs no vocabulary knowledge.

- `clip`: CLIP's byte-level BPE, built from the `bpe_simple_vocab_16e6.txt.gz` that the
  open_clip wheel ships; ids equal open_clip's `SimpleTokenizer` (see tests for the cases).
  open_clip additionally runs `ftfy.fix_text` and `html.unescape`, which only change broken
  or HTML-escaped text; callers should send clean text.
- `words`: a small word-level vocabulary for `tiny` (CLIP's 49,408-row embedding table would
  dominate a model this small). Same framing: <start_of_text> … <end_of_text>, zero padding,
  and <end_of_text> is the largest id, because CLIP's text pooling takes the argmax id.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors

SOT, EOT = "<start_of_text>", "<end_of_text>"
CLIP_PATTERN = r"""<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""


def _frame(tok: Tokenizer, sot: int, eot: int, context_length: int, pad_id: int, pad_token: str) -> Tokenizer:
    tok.post_processor = processors.TemplateProcessing(single=f"{SOT} $A {EOT}", special_tokens=[(SOT, sot), (EOT, eot)])
    tok.enable_truncation(max_length=context_length)
    tok.enable_padding(length=context_length, pad_id=pad_id, pad_token=pad_token)
    return tok


def bytes_to_unicode() -> dict[int, str]:
    """GPT-2/CLIP's reversible byte → printable character map."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs)))


def clip_bpe_path() -> Path:
    import open_clip

    return Path(open_clip.__file__).parent / "bpe_simple_vocab_16e6.txt.gz"


def build_clip(context_length: int = 77, bpe_path: Path | None = None) -> Tokenizer:
    """CLIP's tokenizer, vocabulary and merges exactly as open_clip builds them."""
    lines = gzip.open(bpe_path or clip_bpe_path()).read().decode("utf-8").split("\n")
    merges = [tuple(m.split()) for m in lines[1 : 49152 - 256 - 2 + 1]]
    chars = list(bytes_to_unicode().values())
    vocab = chars + [c + "</w>" for c in chars] + ["".join(m) for m in merges] + [SOT, EOT]
    ids = {t: i for i, t in enumerate(vocab)}
    tok = Tokenizer(models.BPE(vocab=ids, merges=merges, end_of_word_suffix="</w>", unk_token=None, fuse_unk=False))
    tok.normalizer = normalizers.Sequence([normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Strip(), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(CLIP_PATTERN), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens([SOT, EOT])
    # open_clip pads with 0 (the id of "!"); the pad token name is only a label here.
    return _frame(tok, ids[SOT], ids[EOT], context_length, 0, "!")


def build_words(texts: list[str], context_length: int) -> Tokenizer:
    """A word-level tokenizer over the words of `texts` (lower-cased, punctuation split)."""
    norm = normalizers.Sequence([normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Strip(), normalizers.Lowercase()])
    pre = pre_tokenizers.Split(Regex(CLIP_PATTERN), behavior="removed", invert=True)
    words: set[str] = set()
    for t in texts:
        words.update(w for w, _ in pre.pre_tokenize_str(norm.normalize_str(t)))
    vocab = ["<pad>", "<unk>"] + sorted(words) + [SOT, EOT]
    ids = {t: i for i, t in enumerate(vocab)}
    tok = Tokenizer(models.WordLevel(vocab=ids, unk_token="<unk>"))
    tok.normalizer = norm
    tok.pre_tokenizer = pre
    tok.decoder = decoders.WordPiece(prefix="##", cleanup=True)
    tok.add_special_tokens([SOT, EOT, "<pad>"])
    return _frame(tok, ids[SOT], ids[EOT], context_length, 0, "<pad>")


def build(kind: str, texts: list[str], context_length: int) -> Tokenizer:
    """The tokenizer a config asks for (`text.tokenizer`)."""
    if kind == "clip":
        return build_clip(context_length)
    if kind == "words":
        return build_words(texts, context_length)
    raise ValueError(f"unknown tokenizer kind {kind!r}")


def encode(tok: Tokenizer, texts: list[str]) -> list[list[int]]:
    """Padded, truncated ids (each exactly context_length long, ending in <end_of_text> when cut)."""
    return [e.ids for e in tok.encode_batch(texts)]


def load(path: Path) -> Tokenizer:
    return Tokenizer.from_file(str(path))


def vocab_size(tok: Tokenizer) -> int:
    return tok.get_vocab_size(with_added_tokens=True)


def save(tok: Tokenizer, path: Path) -> None:
    tok.save(str(path))
    json.loads(Path(path).read_text())  # fail loudly on a broken file
