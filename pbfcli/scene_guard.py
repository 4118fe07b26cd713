"""Cheap checks of a scene's text before a parser sees it.

Python's TOML parser spends time and memory quadratic in the parts of a dotted key or table
header (a key of 40,000 parts, 80 KB, takes minutes and gigabytes), and in the parts of every
header times the number of headers. A scene's keys are a few parts deep and a scene has a few
dozen, so :func:`check_toml_keys` refuses, in one linear pass over the text, a key of more than
:data:`MAX_KEY_PARTS` parts or a text of more than :data:`MAX_KEYS` keys and headers. YAML's
bombs (aliases expanded inside aliases, deep nesting) are the loader's to refuse
(``pbfcli.scene``).
"""

from __future__ import annotations

import re

from .errors import InputError

#: most parts of one dotted key or table header (the registry's deepest key has 4)
MAX_KEY_PARTS = 8
#: most keys and table headers in one scene text (a scene has a few dozen)
MAX_KEYS = 10_000

# what matters in each state: strings and comments everywhere; dots, '=' and brackets in a key;
# brackets, braces, commas and line ends in a value
_IN_KEY = re.compile(r"[\"'#.=\[\]{},\n]")
_IN_VALUE = re.compile(r"[\"'#\[\]{},\n]")
_BASIC = re.compile(r'(?:[^"\\\n]|\\.)*"?')  # the rest of a "..." string (or its line)
_LITERAL = re.compile(r"['\n]")
_BASIC_MULTI = re.compile(r'(?:[^"\\]|\\.|"(?!""))*"""', re.S)  # the rest of a """...""" one


def check_toml_keys(text: str, source: str = "<scene>") -> None:
    """Refuse TOML text holding a dotted key or header of more than :data:`MAX_KEY_PARTS`
    parts, or more than :data:`MAX_KEYS` keys and headers (one line naming the line)."""
    pos, n = 0, len(text)
    line = 1
    in_key = True  # reading a key (at a line's start, in a header, after '{' or ',' inline)
    header = False  # the key is a [table] or [[array]] header
    parts = 1  # parts of the key read so far
    keys = 0
    nesting: list[str] = []  # '[' arrays and '{' inline tables the value is inside
    while pos < n:
        found = (_IN_KEY if in_key else _IN_VALUE).search(text, pos)
        if found is None:
            break
        c, pos = found.group(), found.end()
        if c == '"':
            if text.startswith('""', pos):  # a multi-line basic string
                end = _BASIC_MULTI.match(text, pos + 2)
                if end is None:
                    break  # unterminated: the parser says where
                line += text.count("\n", pos, end.end())
                pos = end.end()
                while pos < n and text[pos] == '"':  # up to two quotes close the content
                    pos += 1
            else:
                pos = _BASIC.match(text, pos).end()
        elif c == "'":
            if text.startswith("''", pos):  # a multi-line literal string
                end = text.find("'''", pos + 2)
                if end < 0:
                    break
                line += text.count("\n", pos, end)
                pos = end + 3
                while pos < n and text[pos] == "'":
                    pos += 1
            else:
                end = _LITERAL.search(text, pos)  # its closing quote, or the line's end
                pos = n if end is None else end.end() if end.group() == "'" else end.start()
        elif c == "#":
            end = text.find("\n", pos)
            pos = n if end < 0 else end
        elif c == "\n":
            line += 1
            if not nesting:  # a top-level line ends: the next one starts with a key
                in_key, header, parts = True, False, 1
        elif in_key:
            if c == ".":
                parts += 1
                if parts > MAX_KEY_PARTS:
                    raise InputError(f"{source}: line {line}: a key of more than "
                                     f"{MAX_KEY_PARTS} dotted parts; a scene's keys have at "
                                     "most 4 (e.g. domain.piston.motion.type)")
                continue
            if c == "[" and not nesting and parts == 1 and not header:
                header = True  # '[' or '[[' opening a header
                continue
            if c in "=]" or (c == "}" and nesting):
                if c != "]" or header:
                    keys += 1
                    if keys > MAX_KEYS:
                        raise InputError(f"{source}: line {line}: more than {MAX_KEYS:,} keys "
                                         "and tables; a scene has a few dozen")
                parts, header = 1, False
                if c == "=":
                    in_key = False
                elif c == "}":
                    nesting.pop()
                    in_key = False
            elif c == ",":
                parts = 1
        elif c in "[{":
            nesting.append(c)
            in_key = c == "{"
            parts = 1
        elif c in "]}":
            if nesting:
                nesting.pop()
        elif c == "," and nesting and nesting[-1] == "{":
            in_key, parts = True, 1


def check_size(text: str, limit: int, source: str = "<scene>") -> None:
    """Refuse scene text longer than ``limit`` characters."""
    if len(text) > limit:
        raise InputError(f"{source}: the scene is larger than {limit:,} characters; a scene is "
                         "a few kilobytes")
