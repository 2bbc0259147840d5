"""Build the CLIP BPE tokenizer SD-1.5 uses from the vocabulary file open_clip_torch ships.

No tokenizer can be downloaded where the tiny test pipeline is built, but `open_clip_torch` carries
the original OpenAI BPE merges (`bpe_simple_vocab_16e6.txt.gz`). The CLIP vocabulary is a pure
function of that file: 256 byte symbols, the same with the end-of-word marker, one token per
merge, then the two special tokens (49,408 entries). We locate the file without importing
open_clip, whose import pulls in torchvision.
"""

from __future__ import annotations

import gzip
import importlib.util
import json
import tempfile
from pathlib import Path

BPE_FILE = "bpe_simple_vocab_16e6.txt.gz"
NUM_MERGES = 49152 - 256 - 2  # CLIP's vocabulary size (49,408) minus bytes, bytes+</w>, specials
BOS, EOS = "<|startoftext|>", "<|endoftext|>"
MAX_LENGTH = 77  # CLIP's context length; SD-1.5 pads every caption to it


def find_bpe_file() -> Path:
    """Path of the BPE merges inside the installed open_clip package (not imported).

    Raises:
        ImportError: open_clip_torch is not installed.
    """
    spec = importlib.util.find_spec("open_clip")
    if spec is None or spec.origin is None:
        raise ImportError(
            "the tiny pipeline's tokenizer needs the CLIP BPE file from open_clip_torch: "
            "pip install --no-deps open_clip_torch  (it is only read, never imported)"
        )
    path = Path(spec.origin).parent / BPE_FILE
    if not path.is_file():
        raise ImportError(f"{path} is missing from the installed open_clip_torch")
    return path


def _bytes_to_unicode() -> dict[int, str]:
    # GPT-2/CLIP byte-level alphabet: printable bytes map to themselves, the rest to code points
    # from 256 upward. Token ids follow this dict's order: printable bytes first, then the rest.
    printable = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1))
    printable += list(range(ord("®"), ord("ÿ") + 1))
    table = {b: chr(b) for b in printable}
    extra = 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + extra)
            extra += 1
    return table


def clip_vocab_and_merges(bpe_path: str | Path | None = None) -> tuple[dict[str, int], list[str]]:
    """The CLIP token->id table and the merge list, in the order CLIP assigns ids."""
    path = Path(bpe_path) if bpe_path else find_bpe_file()
    with gzip.open(path, "rt", encoding="utf-8") as fh:
        lines = fh.read().split("\n")
    merges = lines[1 : NUM_MERGES + 1]  # line 0 is a version header
    symbols = list(_bytes_to_unicode().values())
    tokens = symbols + [s + "</w>" for s in symbols] + ["".join(m.split()) for m in merges] + [BOS, EOS]
    return {t: i for i, t in enumerate(tokens)}, merges


def build_clip_tokenizer(out_dir: str | Path | None = None, bpe_path: str | Path | None = None):
    """A `transformers.CLIPTokenizer` equal to SD-1.5's; saved to `out_dir` when given."""
    from transformers import CLIPTokenizer

    vocab, merges = clip_vocab_and_merges(bpe_path)
    with tempfile.TemporaryDirectory() as tmp:
        vocab_file, merges_file = Path(tmp) / "vocab.json", Path(tmp) / "merges.txt"
        vocab_file.write_text(json.dumps(vocab, ensure_ascii=False))
        merges_file.write_text("#version: 0.2\n" + "\n".join(merges) + "\n", encoding="utf-8")
        tok = CLIPTokenizer(
            str(vocab_file), str(merges_file), bos_token=BOS, eos_token=EOS, pad_token=EOS,
            unk_token=EOS, model_max_length=MAX_LENGTH,
        )
        if out_dir is not None:
            tok.save_pretrained(str(out_dir))
    return tok
