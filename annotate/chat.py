"""The OpenAI-compatible chat-completions client (standard library only) of the VLM labeller and the
LLM paraphraser.

``POST {base_url}/chat/completions`` with ``model``, ``messages``, ``temperature`` and
``response_format`` ``{"type": "json_object"}``; ``Authorization: Bearer KEY`` when a key is given.
Configuration from flags or the environment: ``{PREFIX}_BASE_URL``, ``{PREFIX}_MODEL``,
``{PREFIX}_API_KEY`` (or ``OPENAI_API_KEY``), PREFIX ``UMI_VLM`` or ``UMI_LLM``.
"""

from __future__ import annotations

import json
import os
import re
import urllib.error
import urllib.request
from typing import Any

__all__ = ["ChatError", "config_from_env", "chat", "parse_json_object"]


class ChatError(Exception):
    """The server could not be asked, or its answer is not what was asked for."""


def config_from_env(
    base_url: str | None, model: str | None, api_key: str | None, prefix: str = "UMI_VLM"
) -> dict[str, str]:
    return {
        "base_url": base_url or os.environ.get(f"{prefix}_BASE_URL", ""),
        "model": model or os.environ.get(f"{prefix}_MODEL", ""),
        "api_key": api_key
        or os.environ.get(f"{prefix}_API_KEY", "")
        or os.environ.get("OPENAI_API_KEY", ""),
    }


def chat(
    base_url: str,
    model: str,
    api_key: str,
    messages: list[dict[str, Any]],
    timeout_s: float,
    temperature: float = 0.0,
    error: type[ChatError] = ChatError,
) -> str:
    """The content of the first choice's message; ``error`` (a ChatError) when there is none."""
    body = json.dumps(
        {
            "model": model,
            "messages": messages,
            "temperature": temperature,
            "response_format": {"type": "json_object"},
        }
    ).encode("utf-8")
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    url = base_url.rstrip("/") + "/chat/completions"
    req = urllib.request.Request(url, data=body, headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            reply = json.loads(resp.read().decode("utf-8"))
    except urllib.error.HTTPError as exc:
        raise error(f"{url}: HTTP {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, TimeoutError, OSError) as exc:
        raise error(f"{url}: {exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{url}: reply is not JSON ({exc})") from None
    try:
        content = reply["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise error("reply has no choices[0].message.content") from None
    if not isinstance(content, str):
        raise error("choices[0].message.content is not text")
    return content


def parse_json_object(content: str, error: type[ChatError] = ChatError) -> dict[str, Any]:
    """The JSON object of an answer (a fenced ```json block is accepted)."""
    text = content.strip()
    fence = re.search(r"```(?:json)?\s*(.*?)```", text, re.S)
    if fence:
        text = fence.group(1)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"answer is not JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(doc, dict):
        raise error("answer is not a JSON object")
    return doc
