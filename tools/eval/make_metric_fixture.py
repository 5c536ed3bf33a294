"""Writes tests/fixtures/eval/metric_pairs.json: BLEU-4 and ROUGE-1/2/L of varied sentence pairs,
computed exactly as LLaMA-Factory's `ComputeSimilarity` does (nltk sentence_bleu over characters
with smoothing method 3; rouge_chinese F-scores over jieba tokens; each x100, rounded to 4
decimals; zeros when either side has no token).

Run from the repository root:
    python tools/eval/make_metric_fixture.py
Requirements: tools/requirements-eval.txt.
"""

import glob
import json
import os

import jieba
from nltk.translate.bleu_score import SmoothingFunction, sentence_bleu
from rouge_chinese import Rouge

DATA = "../shared/data/openlka-failure-sample"
OUT = "tests/fixtures/eval/metric_pairs.json"


def llamafactory_scores(pred, label):
    """The body of LLaMA-Factory's ComputeSimilarity loop for one (pred, label) pair."""
    hypothesis = list(jieba.cut(pred))
    reference = list(jieba.cut(label))
    if len(" ".join(hypothesis).split()) == 0 or len(" ".join(reference).split()) == 0:
        result = {"rouge-1": {"f": 0.0}, "rouge-2": {"f": 0.0}, "rouge-l": {"f": 0.0}}
    else:
        result = Rouge().get_scores(" ".join(hypothesis), " ".join(reference))[0]
    scores = {k: round(v["f"] * 100, 4) for k, v in result.items()}
    bleu = sentence_bleu([list(label)], list(pred), smoothing_function=SmoothingFunction().method3)
    scores["bleu-4"] = round(bleu * 100, 4)
    return scores, hypothesis, reference


def annotation_reasons():
    reasons = []
    for path in sorted(glob.glob(f"{DATA}/**/annotation.json", recursive=True)):
        with open(path, encoding="utf-8") as f:
            for entry in json.load(f):
                if entry.get("reason"):
                    reasons.append(entry["reason"])
    # Keep order, drop exact duplicates.
    return list(dict.fromkeys(reasons))


def pairs():
    reasons = annotation_reasons()
    assert len(reasons) >= 20, f"only {len(reasons)} reasons found under {DATA}"
    out = []
    # Different real reasons, and the answer form the model gives ("Yes. <reason>").
    for a, b in zip(reasons[0:24], reasons[1:25]):
        out.append((a, b, "different reasons"))
    for a, b in zip(reasons[24:30], reasons[25:31]):
        out.append((f"Yes. {a}", f"Yes. {b}", "different answers"))
    for r in reasons[30:34]:
        out.append((r, r, "identical"))
        out.append((f"Yes. {r}", f"Yes. {r}", "identical answers"))
    for r in reasons[34:38]:
        out.append((r[: len(r) // 2], r, "truncated hypothesis"))
        out.append((r, r[: len(r) // 3], "truncated reference"))
    for r in reasons[38:42]:
        words = r.split()
        out.append((" ".join(reversed(words)), r, "reordered words"))
        half = len(words) // 2
        out.append((" ".join(words[half:] + words[:half]), r, "rotated words"))
    r = reasons[0]
    out += [
        ("Yes.", "Yes.", "short answers"),
        ("No.", "No.", "short answers"),
        ("Yes.", "No.", "short answers"),
        ("No.", f"Yes. {r}", "no vs yes with reason"),
        (f"Yes. {r}", "No.", "yes with reason vs no"),
        ("Yes", "Yes.", "missing punctuation"),
        ("", r, "empty hypothesis"),
        (r, "", "empty reference"),
        ("", "", "both empty"),
        ("   ", "No.", "whitespace hypothesis"),
        ("...", "!!!", "punctuation only"),
        ("Faded laneline; worn paint -- low contrast!!", "Faded laneline, worn paint: low contrast.", "punctuation"),
        ("Lane markings are faded (about 30% visible) at 25.5 m/s.", "Lane markings are faded (about 40% visible) at 25.5 m/s.", "numbers"),
        ("Speed 17.08 m/s, curvature -0.0012 1/m, 2 lanes", "Speed 17.1 m/s, curvature -0.0012 1/m, 3 lanes", "numbers"),
        ("车道线模糊，路面反光严重。", "车道线模糊，夜间光线不足。", "Chinese"),
        ("前方道路施工，车道线被遮挡？请注意！", "道路施工导致车道线被遮挡。请接管车辆！", "Chinese with sentence ends"),
        ("左侧车道线磨损", "左侧车道线磨损", "Chinese identical"),
        ("Yes. 车道线在夜间对比度低", "Yes. Pavement-Laneline Contrast - 车道线对比度低", "mixed Chinese and English"),
        ("the the the the the the the", "the cat is on the mat", "repeated words"),
        ("Glare - sun glare washes out the markings", "Glare", "long vs one word"),
        ("A", "A", "single character"),
        ("ab", "ab", "two characters"),
        ("Line one?\nLine two.", "Line one? Line two.", "newline and question mark"),
        ("Tabs\tand  double  spaces", "Tabs and double spaces", "whitespace variants"),
        ("Wi-Fi v1.2.3 foo_bar-baz a-1.5% e.g. B-52", "Wi Fi v1.2 foo bar 1.5% B-52 3.14.15", "joined identifiers"),
    ]
    return out


def main():
    records = []
    for hyp, ref, kind in pairs():
        scores, hyp_tokens, ref_tokens = llamafactory_scores(hyp, ref)
        records.append(
            {
                "kind": kind,
                "hypothesis": hyp,
                "reference": ref,
                "hypothesis_tokens": hyp_tokens,
                "reference_tokens": ref_tokens,
                "bleu-4": scores["bleu-4"],
                "rouge-1": scores["rouge-1"],
                "rouge-2": scores["rouge-2"],
                "rouge-l": scores["rouge-l"],
            }
        )
    means = {
        k: sum(r[k] for r in records) / len(records) for k in ["bleu-4", "rouge-1", "rouge-2", "rouge-l"]
    }
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w", encoding="utf-8") as f:
        json.dump({"pairs": records, "mean": means}, f, ensure_ascii=False, indent=1)
        f.write("\n")
    print(f"wrote {len(records)} pairs to {OUT}; means {means}")


if __name__ == "__main__":
    main()
