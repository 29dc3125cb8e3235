"""One file per algorithm (CleanRL style), each with its documented config dataclass."""
