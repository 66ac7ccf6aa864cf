"""Convert an upstream VLA-Adapter checkpoint (e.g. LIBERO-Spatial-Pro, on disk) into a HealthConditionedVLA checkpoint.

    python recipes/convert_vla_adapter.py --source ~/checkpoints/LIBERO-Spatial-Pro --output outputs/vla_adapter_spatial_pro

Every upstream tensor is used or refused by name (``hvla.modules.upstream``); an unknown key stops
the conversion, named. The output loads with ``HealthConditionedVLA.from_pretrained`` and runs in
every recipe that takes a checkpoint; ``<output>/conversion.json`` lists what became of each key.
"""

from hvla.configs import parse_config
from hvla.configs.convert_vla_adapter import ConvertVLAAdapterConfig
from hvla.modules.upstream import convert_vla_adapter


def main(config: ConvertVLAAdapterConfig) -> None:
    report = convert_vla_adapter(
        config.source,
        config.output,
        unnorm_key=config.unnorm_key,
        use_health=config.use_health,
        chunk_size=config.chunk_size,
        vit_overrides=config.vit_overrides,
    )
    print(f"{config.source} -> {config.output}: {report.summary()}")


if __name__ == "__main__":
    main(parse_config(ConvertVLAAdapterConfig))
