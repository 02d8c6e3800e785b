{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "0ad22397b5978739e48c625bbf22f0ae87b95828b6167415a09dfc1b13ef0438",
  "key_id": "287ea0ee70e4b1e8",
  "signature": "N+w4e+vHZJBFL6yTPhnc/THrxJy2cz5z6/6ZGoShtNlLe8d2OlcUdTuDu5byCcmyrERD6zKoi0NGW7K1zhqYBw=="
}
