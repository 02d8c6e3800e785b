{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "0ad22397b5978739e48c625bbf22f0ae87b95828b6167415a09dfc1b13ef0438",
  "key_id": "8ab435ed14df16e0",
  "signature": "97Txzu/HRV2at1ZO4cRtTQozeOgUeIwk+dkPyeQQnb/UqWWrlR1lonZywoxmxErYTtVRhOsI326Dqo5WMyE/AA=="
}
