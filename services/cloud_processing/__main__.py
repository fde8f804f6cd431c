from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(
        service_main(
            "services.cloud_processing.service:CloudProcessing",
            "services.cloud_processing.config:CloudProcessingConfig",
        )
    )
