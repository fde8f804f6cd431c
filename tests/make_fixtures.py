"""Write the golden fixtures of proto v1 (run once per new message type; never rewrite old ones)."""

from pathlib import Path

from proto import codec
from tests.proto_samples import samples

if __name__ == "__main__":
    out = Path(__file__).parent / "fixtures" / "proto_v1"
    out.mkdir(parents=True, exist_ok=True)
    for name, msg in samples().items():
        path = out / f"{name}.msgpack"
        if path.exists():
            print(f"keep {path}")
            continue
        path.write_bytes(codec.encode(msg))
        print(f"wrote {path}")
