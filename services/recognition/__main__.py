from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(
        service_main(
            "services.recognition.service:Recognition", "services.recognition.config:RecognitionConfig"
        )
    )
