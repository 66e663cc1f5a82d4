"""The indefinite article of a category name ("a" or "an"), for the existence question
("is there an apple?"), whose wording is this project's, not TiO's. A spelling rule, not a
table: a source's names are open-ended (COCO's, OpenImages' V6 or V7, a custom list)."""

from __future__ import annotations

# Starts of a first word whose vowel letter is sounded /j/ or /w/: "a".
_A_BEFORE_VOWEL = (
    "eu", "ewe", "one", "once", "uni", "use", "usu", "ute", "uti", "ura", "ure", "uri", "uro",
    "uk",
)  # fmt: skip
_UN_PREFIX = ("unin", "unim")  # the prefix un- before in-/im- (an uninvited guest): "an"
# Starts of a first word whose h is silent: "an".
_AN_BEFORE_CONSONANT = ("hour", "honest", "honor", "honour", "heir")


def indefinite_article(name: str) -> str:
    """The article of ``name``, "a" or "an" (its first word decides, whatever its case).

    The rule of written English: "an" before a vowel letter, "a" before a consonant letter,
    with the two families of exceptions where letter and sound disagree at the start:

    * a vowel letter sounding /j/ or /w/ takes "a": ``eu-`` (a European), ``ewe``, ``one``/
      ``once`` (a one-way sign), and ``u`` read /ju/: ``uni-`` (a unicycle, a unicorn),
      ``use``, ``usu-``, ``ute-``/``uti-`` (a utensil), ``ura-``/``ure-``/``uri-``/``uro-``
      (a urinal), ``uk-`` (a ukulele), but ``unin-``/``unim-`` are the prefix un- (an
      uninvited guest);
    * a silent ``h`` takes "an": ``hour``, ``honest``, ``honor``/``honour``, ``heir``.

    The tests pin the article of each of TiO's 601 OpenImages names and of COCO's 80.
    """
    word = name.strip().lower()
    if not word or not word[0].isalpha():
        return "a"
    if word.startswith(_AN_BEFORE_CONSONANT):
        return "an"
    if word[0] in "aeiou":
        if word.startswith(_A_BEFORE_VOWEL) and not word.startswith(_UN_PREFIX):
            return "a"
        return "an"
    return "a"
