"""What the tests and ``lap bench speech`` say to the recogniser besides the commands.

Non-command speech in Korean and English: everyday sentences, and sentences an operator
might say next to the robot, several holding command words ("위치", "녹화", "정지",
"stop", "start", "position") so that the whole-utterance rule is what refuses them.
"""

from __future__ import annotations

from pathlib import Path

NON_COMMANDS_KO: tuple[str, ...] = (
    "안녕하세요 오늘 날씨가 좋네요",
    "점심은 뭐 먹을까요",
    "이 로봇은 정말 빠르게 움직이네요",
    "위치가 조금 틀린 것 같아요",
    "녹화 버튼은 어디에 있나요",
    "정지 신호를 확인해 주세요",
    "잠깐만 기다려 주세요",
    "커피 한 잔 하실래요",
    "회의는 세 시에 시작합니다",
    "펜을 조금 더 아래로 내려 주세요",
    "숫자 팔을 다시 그려 볼까요",
    "오늘 작업은 여기까지입니다",
    "모드가 바뀌었는지 모르겠어요",
    "생산 라인이 멈췄어요",
    "결과가 마음에 들어요",
    "다음 주에 다시 만나요",
    "이 부분을 손으로 밀어 주세요",
    "비가 올 것 같아요",
    "저는 학생입니다",
    "컴퓨터를 다시 켜 주세요",
    "시작하기 전에 물 좀 마실게요",
    "보정이 필요할까요",
)

NON_COMMANDS_EN: tuple[str, ...] = (
    "good morning how are you today",
    "the weather is lovely this afternoon",
    "could you pass me the red marker",
    "I think the position is slightly wrong",
    "where is the stop button on this robot",
    "let us start with a cup of coffee",
    "the lower half of the eight is too big",
    "please wait a moment",
    "my name is Alex and I work here",
    "this robot moves very smoothly",
    "can we record the meeting tomorrow",
    "the production line is running late",
    "I will push the arm a little to the left",
    "what time is lunch",
    "the plate needs a new sheet of paper",
    "seven eight nine ten",
    "okay that looks much better now",
    "do not forget to save the file",
    "the emergency exit is over there",
    "thank you very much for your help",
    "halfway there",
    "accept my apologies",
)


# ------------------------------------------------------------------ distractor sets (data files)

DISTRACTOR_DIR = Path(__file__).with_name("distractors")

#: The bench's distractor sets: name → (file, espeak-ng language).
DISTRACTOR_SETS: dict[str, tuple[str, str]] = {
    "ko-shared": ("ko_shared.txt", "ko"),
    "ko-everyday": ("ko_everyday.txt", "ko"),
    "en": ("en.txt", "en"),
}


def read_sentences(path: Path) -> tuple[str, ...]:
    """One sentence a line; blank lines and ``#`` comments skipped; duplicates refused."""
    out: list[str] = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        s = " ".join(line.split())
        if not s or s.startswith("#"):
            continue
        if s in out:
            raise ValueError(f"{path}:{n}: {s!r} is listed twice")
        out.append(s)
    if not out:
        raise ValueError(f"{path}: no sentences")
    return tuple(out)


def distractors(name: str) -> tuple[str, tuple[str, ...]]:
    """A distractor set by name → (espeak-ng language, sentences)."""
    if name not in DISTRACTOR_SETS:
        raise KeyError(f"no distractor set {name!r}; known: {', '.join(DISTRACTOR_SETS)}")
    file, lang = DISTRACTOR_SETS[name]
    return lang, read_sentences(DISTRACTOR_DIR / file)
