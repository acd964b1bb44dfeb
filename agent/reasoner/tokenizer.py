"""The twin policy's tokenizer: byte-level BPE trained on ECoT-style text (`tokenizers`).

Layout of the ids (vocab_size = 2048 by default):
    0..3            <pad> <s> </s> <unk>
    4..12           the nine ECoT tags, one token each (so a step stops on one id)
    ...             BPE merges (and reserved fillers if the corpus is small)
    V-256..V-1      the 256 action bins (OpenVLA layout: the last 256 ids)
"""

from __future__ import annotations

from . import corpus as ecot_corpus
from . import ecot
from .actions import N_BINS

SPECIALS = ("<pad>", "<s>", "</s>", "<unk>")
PAD, BOS, EOS, UNK = range(4)
DEFAULT_VOCAB = 2048


def build_tokenizer(vocab_size: int = DEFAULT_VOCAB, texts: list[str] | None = None):
    """A `PreTrainedTokenizerFast` with the layout above, trained on `texts` (ECoT-style)."""
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    text_vocab = vocab_size - N_BINS
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    # A tag swallows the space before it, so a step ends on one id and never on a bare space.
    specials = ([AddedToken(t, special=True) for t in SPECIALS]
                + [AddedToken(t, special=True, lstrip=True) for t in ecot.TAGS])
    trainer = trainers.BpeTrainer(vocab_size=text_vocab, special_tokens=specials,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  show_progress=False)
    tok.train_from_iterator(texts or ecot_corpus.corpus(), trainer=trainer)
    fillers = [f"<reserved_{i}>" for i in range(text_vocab - tok.get_vocab_size())]
    tok.add_special_tokens([AddedToken(t, special=True) for t in fillers])
    tok.add_special_tokens([AddedToken(f"<act_{i}>", special=True) for i in range(N_BINS)])
    assert tok.get_vocab_size() == vocab_size, tok.get_vocab_size()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>",
                                   unk_token="<unk>", pad_token="<pad>")
    fast.padding_side = "left"
    return fast


def tag_token_ids(tokenizer) -> dict[str, tuple[int, ...]]:
    """Each tag's ids as the model sees it inside a trace (after a space)."""
    out = {}
    for tag in ecot.TAGS:
        tid = tokenizer.convert_tokens_to_ids(tag)
        if isinstance(tid, int) and tid != tokenizer.unk_token_id:
            out[tag] = (tid,)
        else:  # a Llama-style tokenizer: the tag is several sentencepiece tokens
            out[tag] = tuple(tokenizer.encode(" " + tag, add_special_tokens=False))
    return out


def number_token_values(tokenizer, limit: int = 256) -> dict[int, int]:
    """{id: value} of the tokens that are a whole number below `limit` (pixel coordinates),
    with or without the byte-level space: "156" and "Ġ156" are both 156. A number the BPE
    split ("Ġ4" "5") gives its pieces their own values."""
    out = {}
    for token, tid in tokenizer.get_vocab().items():
        digits = token[1:] if token.startswith("\u0120") else token
        if digits.isascii() and digits.isdigit() and len(digits) <= 3 and int(digits) < limit:
            out[tid] = int(digits)
    return out
