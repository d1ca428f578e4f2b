"""Tables that a benchmark writes into a hand-written document, between two marker lines.

The document keeps its prose; only the text between ``begin`` and ``end`` is the script's (each marker says which
script writes it and that the part between is not edited by hand).
"""


def write_between_markers(doc, begin, end, lines):
    """Replace the text between the lines ``begin`` and ``end`` of the file ``doc`` by ``lines`` (idempotent).
    ValueError naming the file, and ``doc`` unchanged, unless each marker occurs once and ``begin`` comes first."""
    with open(doc) as f:
        text = f.read()
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i or text.count(begin) != 1 or text.count(end) != 1:
        raise ValueError(f'{doc}: needs exactly one line {begin!r} followed by one line {end!r} to write the '
                         f'table between them')
    with open(doc, 'w') as f:
        f.write(text[:i + len(begin)] + '\n' + '\n'.join(lines) + '\n' + text[j:])
