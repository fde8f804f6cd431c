from services.recognition.config import RecognitionConfig
from services.recognition.service import Recognition
from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(service_main(Recognition, RecognitionConfig))
