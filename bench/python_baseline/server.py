"""The server a user would write in Python: FastAPI + uvicorn, onnxruntime and Pillow doing
the same work as sea-serve per request (decode, EXIF, resize, normalise, both heads, pair
scores, top-k captions, top-1 heatmap upsampled to the image size, min-max, β, PNG, JSON).
No batching: each request runs the model on its own.

    SEA_MODEL=models/sea-tiny uvicorn server:app --app-dir bench/python_baseline --port 8090
"""

from __future__ import annotations

import base64
import io
import json
import os
from pathlib import Path

import numpy as np
import onnxruntime as ort
from fastapi import FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from PIL import Image, ImageOps
from tokenizers import Tokenizer

BUNDLE = Path(os.environ.get("SEA_MODEL", "models/sea-tiny"))
M = json.loads((BUNDLE / "manifest.json").read_text())
opts = ort.SessionOptions()
opts.intra_op_num_threads = int(os.environ.get("SEA_INTRA_THREADS", "2"))
VISION = ort.InferenceSession(str(BUNDLE / M["files"][os.environ.get("SEA_VISION_FILE", "vision")]["path"]), opts)
TEXT = ort.InferenceSession(str(BUNDLE / M["files"]["text"]["path"]), opts)
TOK = Tokenizer.from_file(str(BUNDLE / M["text"]["tokenizer"]))
ACTIONS = [a["label"] for a in M["actions"]]
OBJECTS = [o["label"] for o in M["objects"]]
PH_A = {a["label"]: a["phrase"] for a in M["actions"]}
PH_O = {o["label"]: o["phrase"] for o in M["objects"]}
PAIRS = [(ACTIONS.index(a), OBJECTS.index(o)) for a, o in M["pairs"]]
CAPTIONS = [M["captions"]["template"].format(action=PH_A[a], object=PH_O[o]) for a, o in M["pairs"]]
ids = np.array([e.ids for e in TOK.encode_batch(CAPTIONS)], np.int64)
TEXT_EMB = TEXT.run(None, {"input_ids": ids})[0]
TEXT_EMB /= np.linalg.norm(TEXT_EMB, axis=1, keepdims=True)
P = M["preprocess"]
MEAN, STD = np.array(P["mean"], np.float32), np.array(P["std"], np.float32)
GH, GW = M["grid"]["height"], M["grid"]["width"]
BETA = M["heatmap"]["beta"]

app = FastAPI()


def softmax(x):
    e = np.exp(x - x.max())
    return e / e.sum()


def work(data: bytes) -> dict:
    try:
        img = ImageOps.exif_transpose(Image.open(io.BytesIO(data))).convert("RGB")
    except Exception as e:  # noqa: BLE001
        raise HTTPException(400, f"cannot decode image: {e}") from None
    w, h = img.size
    x = np.asarray(img.resize((P["width"], P["height"]), Image.BILINEAR), np.float32) / 255.0
    x = ((x - MEAN) / STD).transpose(2, 0, 1)[None]
    la, lo, pe = VISION.run(None, {"image": np.ascontiguousarray(x)})
    pa, po = softmax(la[0].astype(np.float64)), softmax(lo[0].astype(np.float64))
    scores = np.array([pa[a] * po[o] for a, o in PAIRS])
    scores /= scores.sum()
    top = np.argsort(-scores, kind="stable")[:5]
    patches = pe[0] / np.linalg.norm(pe[0], axis=1, keepdims=True)
    grid = (patches @ TEXT_EMB[top[0]]).reshape(GH, GW).astype(np.float32)
    m = np.asarray(Image.fromarray(grid).resize((w, h), Image.BILINEAR))
    m = (m - m.min()) / (m.max() - m.min() + 1e-10)
    m = np.where(m < BETA, 0, m)
    buf = io.BytesIO()
    Image.fromarray((m * 255).round().astype(np.uint8)).save(buf, format="PNG")
    ys, xs = np.nonzero(m)
    py, px = np.unravel_index(int(np.argmax(m)), m.shape)
    preds = []
    for rank, i in enumerate(top):
        a, o = PAIRS[i]
        p = {"rank": rank + 1, "action": ACTIONS[a], "object": OBJECTS[o], "caption": CAPTIONS[i], "score": float(scores[i]),
             "action_score": float(pa[a]), "object_score": float(po[o])}
        if rank == 0:
            p["heatmap"] = {"width": w, "height": h, "threshold": BETA, "encoding": "png", "data": base64.b64encode(buf.getvalue()).decode(),
                            "peak": {"x": int(px), "y": int(py)},
                            "bbox": [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())] if len(xs) else None,
                            "coverage": float(len(xs) / m.size)}
        preds.append(p)
    return {"model": {"name": M["name"], "version": M["version"]}, "image": {"width": w, "height": h}, "predictions": preds}


@app.post("/v1/affordance")
async def affordance(request: Request):
    return await run_in_threadpool(work, await request.body())


@app.get("/readyz")
def readyz():
    return {"status": "ready"}
