"""Scene descriptions and instructions as token ids, from the generator's own vocabulary.

Nothing is downloaded: the vocabulary is the words the scene generator can produce (material and
shape names, a few instruction words, units, punctuation) plus the ten digits, and numbers are
spelled digit by digit with a fixed format (`0.52`), so every value the generator can write has a
lossless tokenisation. Descriptions are built directly as token ids under jit (one scene is a
pure function of its `Objects`); `decode` turns ids back into the text, and `encode` tokenises
any string with the same rules (unknown words -> `<unk>`), e.g. a hand-written instruction:

    decode(describe(objects)) == "3 objects: wood box (0.52 kg, mu=0.40), rubber sphere (...), ..."
    encode("reach the heaviest object", length=8)

The description lists existing objects in slot order as `<material> <shape> (<mass> kg,
mu=<friction>)`; masses are clipped to 9.99 kg (the catalogue's heaviest object, a 9 cm steel
box, is 5.7 kg).
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np

from mjxlab.tasks.tabletop import materials as mat_lib
from mjxlab.tasks.tabletop import scenes as scenes_lib
from mjxlab.tasks.tabletop import sdf as sdf_lib

PAD, CLS, UNK = "<pad>", "<cls>", "<unk>"
PUNCTUATION = (":", ",", "(", ")", "=", ".")
DIGITS = tuple("0123456789")
WORDS = ("object", "objects", "kg", "mu", "reach", "the", "heaviest", "lightest")
VOCAB: tuple[str, ...] = (PAD, CLS, UNK, *PUNCTUATION, *DIGITS, *WORDS, *mat_lib.NAMES, *sdf_lib.SHAPE_NAMES)
TOKEN_ID = {tok: i for i, tok in enumerate(VOCAB)}
VOCAB_SIZE = len(VOCAB)
PAD_ID, CLS_ID = TOKEN_ID[PAD], TOKEN_ID[CLS]

INSTRUCTIONS = ("reach the heaviest object", "reach the lightest object")
INSTRUCTION_LENGTH = 8
_OBJECT_TOKENS = 17  # material shape ( d . d d kg , mu = d . d d ) ,
_HEADER_TOKENS = 4  # <cls> n objects :


def description_length(max_objects: int) -> int:
    return _HEADER_TOKENS + _OBJECT_TOKENS * max_objects


def _ids(*tokens: str) -> jax.Array:
    return jnp.array([TOKEN_ID[t] for t in tokens], jnp.int32)


def _number(x: jax.Array) -> jax.Array:
    """x in [0, 9.99] -> token ids of 'd.dd' [4]."""
    cents = jnp.round(jnp.clip(x, 0.0, 9.99) * 100).astype(jnp.int32)
    digit0 = TOKEN_ID["0"]
    return jnp.stack([digit0 + cents // 100, jnp.int32(TOKEN_ID["."]), digit0 + (cents // 10) % 10, digit0 + cents % 10])


def describe(obj: scenes_lib.Objects) -> jax.Array:
    """Token ids [description_length(N)] of the scene's ground-truth description (pure, jit-able)."""
    n_slots = obj.shape.shape[0]
    order = jnp.argsort(~obj.exists, stable=True)  # existing objects first, in slot order
    n = obj.exists.sum()
    material_ids = jnp.array([TOKEN_ID[m] for m in mat_lib.NAMES], jnp.int32)
    shape_ids = jnp.array([TOKEN_ID[s] for s in sdf_lib.SHAPE_NAMES], jnp.int32)

    def block(k):
        i = order[k]
        toks = jnp.concatenate([
            jnp.stack([material_ids[obj.material[i]], shape_ids[obj.shape[i]]]), _ids("("), _number(obj.mass[i]),
            _ids("kg", ",", "mu", "="), _number(obj.friction[i]), _ids(")", ",")])
        toks = toks.at[-1].set(jnp.where(k == n - 1, PAD_ID, toks[-1]))  # no comma after the last object
        return jnp.where(k < n, toks, PAD_ID)

    header = jnp.stack([jnp.int32(CLS_ID), TOKEN_ID["0"] + n.astype(jnp.int32),
                        jnp.where(n == 1, TOKEN_ID["object"], TOKEN_ID["objects"]), jnp.int32(TOKEN_ID[":"])])
    return jnp.concatenate([header, jax.vmap(block)(jnp.arange(n_slots)).reshape(-1)])


def instruction(index: jax.Array) -> jax.Array:
    """Token ids [INSTRUCTION_LENGTH] of INSTRUCTIONS[index] (traced index ok)."""
    table = jnp.asarray(np.stack([encode(t, INSTRUCTION_LENGTH) for t in INSTRUCTIONS]))
    return table[index]


_SPLIT = re.compile(r"<[a-z]+>|[a-z_]+|\d|[^\sa-z\d]")


def encode(text: str, length: int) -> np.ndarray:
    """Any text -> ids [length]: <cls> first, then words / single digits / punctuation, padded.
    Raises if the text does not fit, naming the length to use."""
    toks = [CLS] + [t for t in _SPLIT.findall(text.lower()) if t != CLS]
    if len(toks) > length:
        raise ValueError(f"text has {len(toks)} tokens but length={length}; pass length >= {len(toks)}")
    ids = [TOKEN_ID.get(t, TOKEN_ID[UNK]) for t in toks]
    return np.array(ids + [PAD_ID] * (length - len(ids)), np.int32)


def decode(ids) -> str:
    """Token ids -> text (drops <cls> and <pad>; joins digits and tight punctuation)."""
    out = ""
    for i in np.asarray(ids).tolist():
        tok = VOCAB[i]
        if tok in (PAD, CLS):
            continue
        tight_left = tok in (",", ")", ":", ".", "=") or (tok in DIGITS and (out[-1:].isdigit() or out[-1:] in (".", "=")))
        tight_left = tight_left or out[-1:] == "(" or (out[-1:] == "." and tok in DIGITS)
        out += tok if (tight_left or not out) else " " + tok
    return out
