{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "4f0bec8eb9dbd9f0b12bba8a0d338c79e671029b3421a8719713df3112aeade6",
  "key_id": "8ab435ed14df16e0",
  "signature": "V+skGmw+s2tzF1ci4HFtGsGE05mT0ifECg6X6foZaLhdUJBm2WS4j27JF+se2uyvnBhCRxNLfez0iyfk1FwuAA=="
}
