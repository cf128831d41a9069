"""tokenizer.json parity with open_clip's own tokenizer, and the tiny vocabulary's framing."""

import pytest

from sea import tokenizer as T

TRICKY = [
    "I will cut with the knife",
    "  Hello,   WORLD!! I'm going to hold it's 123 ",
    "naïve café — ünïcødé ☃ 🤖 日本語のテキスト",
    "don't   stop\tnow\nplease",
    "",
    "a" * 300,
    " ".join(["word"] * 100),  # truncated at 77 with <end_of_text> last
    "C++/C# e-mail: someone@example.com (50%) $3.14",
    "I'll   we've they're you'd SHE'S",
]


@pytest.fixture(scope="module")
def clip_pair():
    import open_clip

    return T.build_clip(77), open_clip.get_tokenizer("ViT-B-16")


@pytest.mark.parametrize("text", TRICKY)
def test_clip_ids_equal_open_clip(clip_pair, text):
    ours, ref = clip_pair
    assert ours.encode(text).ids == ref([text])[0].tolist()


def test_clip_truncation_and_padding(clip_pair):
    ours, _ = clip_pair
    long = ours.encode(" ".join(["word"] * 100)).ids
    assert len(long) == 77 and long[-1] == 49407 and long[0] == 49406
    short = ours.encode("hi").ids
    assert len(short) == 77 and short[3:] == [0] * 74
    assert T.vocab_size(ours) == 49408


def test_words_tokenizer_frames_like_clip():
    tok = T.build_words(["I will cut with the knife", "I'm going to hold the cup"], 16)
    ids = tok.encode("I will cut with the knife").ids
    eot = T.vocab_size(tok) - 1
    assert len(ids) == 16 and ids[0] == eot - 1 and ids[7] == eot and ids[8:] == [0] * 8
    assert max(ids) == eot  # CLIP's text pooling takes the argmax id
    long = tok.encode(" ".join(["knife"] * 40)).ids
    assert len(long) == 16 and long[-1] == eot
    assert tok.encode("I will juggle the knife").tokens[3] == "<unk>"
