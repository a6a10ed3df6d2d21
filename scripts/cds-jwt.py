#!/usr/bin/env python3
"""Test helper for the CDS Hooks endpoints: a client file for a key, a signed JWT, a hook call.

Signs with the openssl command line (no Python packages needed). Keys: an EC P-384 or P-256
private key, or an RSA one, as PEM.

  cds-jwt.py client-file --key KEY.pem --kid KID --iss ISS          > cds-clients.json
  cds-jwt.py token       --key KEY.pem --kid KID --iss ISS --aud URL [--alg ES384]
  cds-jwt.py hook-call   [--window examples/window-typical.json] [--hook patient-view]

`hook-call` prints a CDS request whose prefetch holds the window's records as FHIR resources,
moved so that the window ends now (the service advises at its own clock).
"""

import argparse
import base64
import datetime as dt
import json
import subprocess
import sys
import time
import uuid


def b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def openssl(*args: str, stdin: bytes = b"") -> bytes:
    return subprocess.run(["openssl", *args], input=stdin, check=True, capture_output=True).stdout


def key_kind(key: str) -> str:
    text = openssl("pkey", "-in", key, "-noout", "-text").decode()
    if "ASN1 OID: secp384r1" in text or "NIST CURVE: P-384" in text:
        return "P-384"
    if "ASN1 OID: prime256v1" in text or "NIST CURVE: P-256" in text:
        return "P-256"
    return "RSA"


def jwk(key: str, kid: str) -> dict:
    kind = key_kind(key)
    if kind == "RSA":
        modulus = openssl("rsa", "-in", key, "-noout", "-modulus").decode().strip().split("=", 1)[1]
        return {"kty": "RSA", "n": b64(bytes.fromhex(modulus)), "e": "AQAB", "kid": kid, "alg": "RS384", "use": "sig"}
    der = openssl("pkey", "-in", key, "-pubout", "-outform", "DER")
    n = 48 if kind == "P-384" else 32
    point = der[-(2 * n + 1):]
    return {"kty": "EC", "crv": kind, "x": b64(point[1:n + 1]), "y": b64(point[n + 1:]), "kid": kid,
            "alg": "ES384" if n == 48 else "ES256", "use": "sig"}


def der_to_raw(sig: bytes, n: int) -> bytes:
    """An ECDSA signature from DER (SEQUENCE of two INTEGERs) to JWS's r || s."""
    assert sig[0] == 0x30
    i = 2 if sig[1] < 0x80 else 2 + (sig[1] & 0x7F)
    out = b""
    for _ in range(2):
        assert sig[i] == 0x02
        length = sig[i + 1]
        value = sig[i + 2:i + 2 + length].lstrip(b"\x00")
        out += value.rjust(n, b"\x00")
        i += 2 + length
    return out


def token(key: str, kid: str, iss: str, aud: str, alg: str, lifetime: int) -> str:
    now = int(time.time())
    header = {"alg": alg, "typ": "JWT", "kid": kid}
    claims = {"iss": iss, "aud": aud, "iat": now, "exp": now + lifetime, "jti": str(uuid.uuid4())}
    signing_input = f"{b64(json.dumps(header).encode())}.{b64(json.dumps(claims).encode())}".encode()
    digest = {"ES384": "-sha384", "RS384": "-sha384", "ES256": "-sha256", "RS256": "-sha256"}[alg]
    sig = openssl("dgst", digest, "-sign", key, stdin=signing_input)
    if alg.startswith("ES"):
        sig = der_to_raw(sig, 48 if alg == "ES384" else 32)
    return f"{signing_input.decode()}.{b64(sig)}"


def shifted_window(path: str) -> dict:
    w = json.load(open(path))
    parse = lambda s: dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
    shift = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=1) - parse(w["decision_time"])
    fmt = lambda s: (parse(s) + shift).isoformat(timespec="seconds")
    w["decision_time"] = fmt(w["decision_time"])
    for key in ("glucose", "insulin", "nutrition"):
        for r in w.get(key, []):
            r["time"] = fmt(r["time"])
    return w


def hook_call(window: str, hook: str) -> dict:
    w = shifted_window(window)
    patient = {"reference": f"Patient/{w['patient_id']}"}
    ucum = "http://unitsofmeasure.org"
    glucose = [{"resource": {
        "resourceType": "Observation", "id": f"bg-{k}", "status": "final",
        "code": {"coding": [{"system": "http://loinc.org", "code": "41653-7" if g["unit"] == "mg/dL" else "14743-9"}]},
        "subject": patient, "effectiveDateTime": g["time"],
        "valueQuantity": {"value": g["value"], "unit": g["unit"], "system": ucum, "code": g["unit"]}}}
        for k, g in enumerate(w["glucose"])]
    ins = w["insulin"]
    insulin = []
    for k, r in enumerate(ins):
        if r["rate_u_per_h"] == 0:
            continue
        period = {"start": r["time"]}
        if k + 1 < len(ins):
            period["end"] = ins[k + 1]["time"]
        insulin.append({"resource": {
            "resourceType": "MedicationAdministration", "id": f"ins-{k}",
            "status": "completed" if k + 1 < len(ins) else "in-progress",
            "medicationCodeableConcept": {"coding": [{"system": "http://www.nlm.nih.gov/research/umls/rxnorm", "code": "253182"}]},
            "subject": patient, "effectivePeriod": period,
            "dosage": {"rateQuantity": {"value": r["rate_u_per_h"], "unit": "U/h", "system": ucum, "code": "U/h"}}}})
    feeds = w["nutrition"]
    administration = []
    for k, f in enumerate(feeds):
        if f["rate_ml_per_h"] == 0:
            continue
        period = {"start": f["time"]}
        if k + 1 < len(feeds):
            period["end"] = feeds[k + 1]["time"]
        administration.append({"schedule": {"repeat": {"boundsPeriod": period}},
                               "rateQuantity": {"value": f["rate_ml_per_h"], "unit": "mL/h", "system": ucum, "code": "mL/h"}})
    order = {"resource": {"resourceType": "NutritionOrder", "id": "feed", "status": "active", "patient": patient,
                          "enteralFormula": {"baseFormulaProductName": "Standard 1.0", "administration": administration}}}
    bundle = lambda entries: {"resourceType": "Bundle", "type": "searchset", "entry": entries}
    return {
        "hook": hook, "hookInstance": str(uuid.uuid4()),
        "context": {"userId": "Practitioner/example", "patientId": w["patient_id"]},
        "prefetch": {"glucose": bundle(glucose), "weight": None, "insulin": bundle(insulin),
                     "feeds": bundle([order] if administration else [])},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("client-file")
    t = sub.add_parser("token")
    for s in (c, t):
        s.add_argument("--key", required=True)
        s.add_argument("--kid", required=True)
        s.add_argument("--iss", required=True)
    t.add_argument("--aud", required=True, help="the exact URL to be called")
    t.add_argument("--alg", default=None, help="ES384 (P-384 key), ES256 (P-256 key), RS384 or RS256 (RSA key)")
    t.add_argument("--lifetime", type=int, default=300)
    h = sub.add_parser("hook-call")
    h.add_argument("--window", default="examples/window-typical.json")
    h.add_argument("--hook", default="patient-view", choices=["patient-view", "order-sign"])
    a = p.parse_args()
    if a.command == "client-file":
        json.dump({"clients": [{"iss": a.iss, "jwks": {"keys": [jwk(a.key, a.kid)]}}]}, sys.stdout, indent=2)
        print()
    elif a.command == "token":
        alg = a.alg or {"P-384": "ES384", "P-256": "ES256", "RSA": "RS384"}[key_kind(a.key)]
        print(token(a.key, a.kid, a.iss, a.aud, alg, a.lifetime))
    else:
        json.dump(hook_call(a.window, a.hook), sys.stdout)
        print()


if __name__ == "__main__":
    main()
